"""--batch-envs: lockstep rollouts decode B prefixes as one call. In float64 every decoder gives the very tokens of
its unbatched run (each row its own seed and previous chunk), so the episodes are the same; slots refill until the
unit's episodes are done, each run once, with one decode row per environment and call."""
import numpy as np
import pandas as pd
import pytest
import torch
from conftest import importorskip_extra, tiny_model

from bench import run as bench_run
from bench.execution.batched import run_lockstep
from bench.execution.policy import TokenPolicy
from bench.execution.rollout import Episode, run_episode
from decoders import get_decoder
from models.hf import random_hf_model
from models.synthetic import random_model, random_prefix
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from suites import get_suite

EPISODES, SLOTS = 7, 3


class Cut:
    """An environment that truncates after a seed-dependent number of steps (5..15): episodes end at different
    steps, mid-chunk too, so slots fall out of step and refill at different times."""

    def __init__(self, env):
        self.env, self.left = env, 0

    def reset(self, seed=None, **kw):
        self.left = 5 + seed % 11
        return self.env.reset(seed=seed, **kw)

    def step(self, a):
        obs, r, term, trunc, info = self.env.step(a)
        self.left -= 1
        return obs, r, term, trunc or self.left <= 0, info

    def __getattr__(self, name):
        return getattr(self.env, name)


@pytest.fixture(scope="module")
def world():
    suite = get_suite("metaworld")
    task = suite.task("reach")
    model = tiny_model().double().eval()
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    envs = [Cut(task.make_env()) for _ in range(SLOTS)]
    return suite, task, model, tok, envs


@pytest.fixture
def token_ids(monkeypatch):
    """Every decode row also keeps the call's token ids."""
    real = Episode.take

    def take(self, chunk):
        real(self, chunk)
        self.decodes[-1]["ids"] = tuple(self.policy.last["token_ids"].tolist())
    monkeypatch.setattr(Episode, "take", take)


def _policy(model, tok, decoder, opts):
    return TokenPolicy(model, tok, InstructionTokenizer(max_len=12), decoder, opts, seed=3)


@pytest.mark.parametrize("decoder,opts", [
    ("ar", {}), ("jacobi", {}), ("jacobi", {"init": "prev"}), ("jacobi_commit", {}), ("early_exit", {"sigma": 2}),
    ("early_exit", {"sigma": 1, "init": "prev"}), ("one_forward", {}), ("fastv", {"k": 1, "ratio": 0.5}),
])
def test_batched_rollouts_equal_unbatched_float64(world, token_ids, decoder, opts):
    suite, task, model, tok, envs = world
    seed = lambda e: suite.seed("reach", "eval", e)                       # noqa: E731
    single = _policy(model, tok, decoder, opts)
    alone = {e: run_episode(envs[0], single, task, seed(e)) for e in range(EPISODES)}
    base = _policy(model, tok, decoder, opts)
    slots = list(zip(envs, [base] + [base.spawn() for _ in range(SLOTS - 1)]))
    together = {e: (row, decs) for e, _, row, decs in run_lockstep(slots, task, list(range(EPISODES)), seed,
                                                                     warmup_calls=2)}
    assert sorted(together) == list(range(EPISODES))
    for e in range(EPISODES):
        (r1, d1), (rb, db) = alone[e], together[e]
        assert r1["error"] is None and rb["error"] is None
        assert (r1["steps"], r1["success"]) == (rb["steps"], rb["success"])
        assert [d["ids"] for d in d1] == [d["ids"] for d in db], f"episode {e}: tokens differ at batch {SLOTS}"
        assert [d["iterations"] for d in d1] == [d["iterations"] for d in db]
    sizes = [d["batch_size"] for _, decs in together.values() for d in decs]
    assert max(sizes) == SLOTS and min(sizes) >= 1             # batched calls, and slots out of step at times


def test_slots_refill_until_every_episode_ran_once(world):
    suite, task, model, tok, envs = world
    base = _policy(model, tok, "ar", {})
    slots = list(zip(envs, [base] + [base.spawn() for _ in range(SLOTS - 1)]))
    order = list(range(10, 10 + EPISODES))
    done = list(run_lockstep(slots, task, order, lambda e: suite.seed("reach", "eval", e)))
    assert sorted(e for e, *_ in done) == order                  # each exactly once
    for e, seed, row, decs in done:
        assert seed == suite.seed("reach", "eval", e) and row["steps"] == 5 + seed % 11
        # one decode row per call of this environment: every 4 steps (the chunk) from step 0
        assert [d["step"] for d in decs] == list(range(0, row["steps"], 4))
        for d in decs:
            assert 1 <= d["batch_size"] <= SLOTS
            assert d["latency_share_s"] == pytest.approx(d["latency_s"] / d["batch_size"])


def test_a_crash_in_a_batched_call_fails_its_episodes_and_the_rest_go_on(world, monkeypatch):
    from bench.execution import batched
    suite, task, model, tok, envs = world
    base = _policy(model, tok, "ar", {})
    slots = list(zip(envs, [base] + [base.spawn() for _ in range(SLOTS - 1)]))
    real, calls = batched.act_all, {"n": 0}

    def flaky(policies, observations):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated decoder crash")
        return real(policies, observations)
    monkeypatch.setattr(batched, "act_all", flaky)
    done = {e: row for e, _, row, _ in run_lockstep(slots, task, list(range(EPISODES)),
                                                     lambda e: suite.seed("reach", "eval", e))}
    assert sorted(done) == list(range(EPISODES))
    failed = [e for e, row in done.items() if row["error"]]
    assert failed == [0, 1, 2]                 # the three slots of the second call (all in step then)
    assert all("simulated decoder crash" in done[e]["error"] and not done[e]["success"] for e in failed)


def test_cli_batch_envs_records_per_environment(tiny_ckpt, tmp_path):
    """Through the process pool: 2 workers, 6 episodes of one (method, task) in 2 units of 3, on 3 slots each."""
    out = tmp_path / "b3"
    args = ["--suite", "metaworld", "--no-plots", "--decoder", "jacobi", "--model", str(tiny_ckpt), "--tasks", "reach",
            "--episodes", "6", "--out", str(out)]
    assert bench_run.main([*args, "--workers", "2", "--batch-envs", "3"]) == 0
    eps, decs = pd.read_parquet(out / "episodes.parquet"), pd.read_parquet(out / "decodes.parquet")
    assert sorted(eps.episode) == list(range(6)) and (eps.batch_envs == 3).all() and eps.error.isna().all()
    assert not decs.duplicated(["task", "episode", "step"]).any()
    assert decs.groupby("episode").size().to_dict() == {e: -(-s // 4) for e, s in zip(eps.episode, eps.steps)}
    assert decs.batch_size.max() == 3 and (decs.batch_size >= 1).all()
    assert bench_run.main([*args, "--workers", "1", "--resume"]) == 2   # another batch size: latencies differ


@pytest.mark.parametrize("args,needle", [
    (["--batch-envs", "0"], "--batch-envs 0 is out of range — valid: an integer >= 1"),
    (["--batch-envs", "two"], "--batch-envs 'two' is not an integer"),
])
def test_bad_batch_envs_is_refused(args, needle, capsys):
    assert bench_run.main(["--workers", "1", *args]) == 2
    assert needle in capsys.readouterr().err


def _model(family: str):
    """Our model, or a `transformers` one of that family (skipped, naming the [hf] extra, without transformers)."""
    if family == "ours":
        return random_model("small", 0.3, seed=4, dtype=torch.float64, image_size=16, patch=8)
    importorskip_extra("transformers")
    return random_hf_model(family, "tiny", weight_std=0.1, attn="eager", chunk=4, action_dim=4).to(torch.float64)


@pytest.mark.parametrize("family", ["ours", "llama", "gpt2"])
@pytest.mark.parametrize("decoder,opts", [
    ("ar", {}), ("jacobi", {}), ("jacobi_commit", {}), ("early_exit", {"sigma": 2}), ("one_forward", {}),
    ("relaxed", {"tau": 2}), ("fastv", {"k": 1, "ratio": 0.5}),
])
def test_each_row_of_a_batch_decodes_as_alone_float64(decoder, opts, family):
    """The decoder level under bench.execution.policy.act_batch: a batch with one seed per row gives every row the tokens and
    pass count of that row alone, for our model and `transformers` ones."""
    dec, model = get_decoder(decoder), _model(family)
    pre, seeds = random_prefix(model.cfg, 5, seed=9), [11, 12, 13, 14, 15]
    extra = {"seed": seeds} if "seed" in dec.options else {}
    opts = dec.resolve(model, **opts)
    # one seed per row is how act_batch calls (its options resolved once, then validate=False)
    batch, _, _ = dec.run(model, pre, validate=False, **{**opts, **extra})
    for i, s in enumerate(seeds):
        one, _, _ = dec.run(model, {k: v[i:i + 1] for k, v in pre.items()}, validate=False,
                            **{**opts, **({"seed": s} if extra else {})})
        assert torch.equal(one.tokens[0], batch.tokens[i]), f"{family} {decoder}: row {i}"
        assert int(one.forward_passes[0]) == int(batch.forward_passes[i])
