"""Paired success comparison (bench.report.paired): the difference over shared episodes, its interval, the errors."""
import pandas as pd
import pytest

from bench.report.paired import load_method, load_pooled, main, paired_difference


def episodes(method: str, success: list[bool], tasks=("a", "b"), first: int = 0) -> pd.DataFrame:
    n = len(success)
    return pd.DataFrame({"suite": "s", "method": method, "task": [tasks[i % len(tasks)] for i in range(n)],
                         "episode": [first + i // len(tasks) for i in range(n)],
                         "seed": [100 + first + i // len(tasks) for i in range(n)], "success": success,
                         "error": None})


def test_difference_counts_only_shared_episodes_and_discordant_pairs():
    a = episodes("ar", [True, True, False, True, False, True, True, True])
    b = episodes("jacobi", [True, False, True, False, False, True, True, True, True, True])   # 2 more episodes
    r = paired_difference(a, b, n_boot=2000)
    assert r["pairs"] == 8 and r["unpaired_b"] == 2 and r["unpaired_a"] == 0
    assert (r["only_a"], r["only_b"]) == (2, 1)
    assert r["difference"] == pytest.approx(100 * (1 - 2) / 8)
    assert r["lo"] <= r["difference"] <= r["hi"] and r["lo"] < r["hi"]
    assert r["per_task"]["a"]["pairs"] == 4
    same = paired_difference(a, a.assign(method="copy"))
    assert same["difference"] == 0 and same["lo"] == 0 and same["hi"] == 0


def test_errors_name_the_problem_and_what_is_valid(tmp_path, capsys):
    a = episodes("ar", [True, False])
    with pytest.raises(ValueError, match="share no episode"):
        paired_difference(a, episodes("j", [True, True], first=10))
    with pytest.raises(ValueError, match="repeated episodes"):
        paired_difference(pd.concat([a, a]), a)
    pd.concat([a, episodes("jacobi@m", [False, False])]).to_parquet(tmp_path / "episodes.parquet")
    assert len(load_method(f"{tmp_path}:jacobi@m")) == 2
    with pytest.raises(ValueError, match="valid: ar, jacobi@m"):
        load_method(f"{tmp_path}:consistency")
    with pytest.raises(FileNotFoundError, match="no episodes file"):
        load_method(f"{tmp_path / 'nope'}:ar")
    with pytest.raises(ValueError, match="expected RUN:METHOD"):
        load_method(str(tmp_path))
    assert main([f"{tmp_path}:ar", f"{tmp_path}:jacobi@m"]) == 0
    assert "B - A = -50.0 points" in capsys.readouterr().out
    assert main([f"{tmp_path}:ar", f"{tmp_path}:nope"]) == 2
    later = tmp_path / "later"
    later.mkdir()
    episodes("ar", [True, True], first=5).to_parquet(later / "episodes.parquet")
    assert len(load_pooled(f"{tmp_path}:ar+{later}:ar")) == 4
    assert main([f"{tmp_path}:ar+{tmp_path}:ar", f"{tmp_path}:jacobi@m"]) == 2     # the same episodes twice
    assert "repeated episodes" in capsys.readouterr().err
