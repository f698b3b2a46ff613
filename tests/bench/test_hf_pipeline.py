"""The whole pipeline on a `transformers` architecture: training.train --arch, training.distill from that teacher,
bench.run / bench.tools.micro on its checkpoint; and the --device / --dtype / --action-space errors before any work
(those run without `transformers` too: the other tests skip there, naming the [hf] extra)."""
import json

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import importorskip_extra

from bench import run as bench_run
from bench.tools import micro
from models.checkpoint import load_checkpoint, save_checkpoint
from models.hf import random_hf_model
from models.tokenizers import ActionTokenizer, InstructionTokenizer
from suites.collect import collect
from training import train
from training.distill import collect_trajectories, load_trajectories, train_student

TINY = ["--d-model", "32", "--layers", "2", "--heads", "2", "--batch", "8", "--steps", "6", "--eval-every", "3",
        "--threads", "1"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "reach.hdf5"
    collect("metaworld", ["reach"], 2, path, progress=False)
    return str(path)


@pytest.fixture
def transformers_installed():
    importorskip_extra("transformers")


@pytest.fixture(scope="module")
def hf_ckpt(tmp_path_factory):
    """A random-weight Llama policy for Meta-World's shapes (39 state values, 4 proprio, 4 action dims)."""
    importorskip_extra("transformers")
    model = random_hf_model("llama", "tiny", weight_std=0.1, chunk=4, action_dim=4, instr_len=12, suite="metaworld")
    tok = ActionTokenizer(np.full(4, -1.0), np.full(4, 1.0))
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "llama", model, tok, InstructionTokenizer(max_len=12),
                           {"kind": "teacher", "hyper": {"obs_keys": ["state", "proprio"]}})


def test_train_arch_llama_writes_a_loadable_checkpoint_and_resumes_bit_for_bit(transformers_installed, demos, tmp_path):
    common = ["--suite", "metaworld", "--data", demos, "--arch", "llama", *TINY, "--save-every", "3"]
    train.main([*common, "--out", str(tmp_path / "full"), "--state", str(tmp_path / "s.pt")])
    train.main([*common, "--out", str(tmp_path / "resumed"), "--state", str(tmp_path / "s.pt"), "--resume"])
    a, _, _, cfg = load_checkpoint(tmp_path / "full", suite="metaworld", action_dim=4)
    b = load_checkpoint(tmp_path / "resumed")[0]
    assert type(a.lm).__name__ == "LlamaForCausalLM" and a.lm.config.hidden_size == 32
    assert cfg["record"]["hyper"]["arch"] == "llama" and (tmp_path / "full" / "lm" / "model.safetensors").is_file()
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    # another architecture is not this run's state: refused in one line (common.cli), exit 2
    assert train.main(["--suite", "metaworld", "--data", demos, *TINY, "--out", str(tmp_path / "x"),
                       "--state", str(tmp_path / "s.pt"), "--resume"]) == 2


@pytest.mark.parametrize("args, needle", [
    (["--arch", "bert"], "--arch 'bert' is unknown; valid: ours, llama, qwen2, gpt2"),
    (["--arch", "llama", "--obs", "image,proprio"], "not image; valid: --obs state,proprio"),
    (["--device", "tpu"], "valid: cpu, cuda"),
    (["--dtype", "float64"], "valid: float32, bfloat16, float16"),
])
def test_train_errors_name_what_is_valid(demos, tmp_path, args, needle, capsys):
    assert train.main(["--suite", "metaworld", "--data", demos, *TINY, "--out", str(tmp_path / "o"), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and needle.replace("; valid:", " — valid:") in err, err


def test_bfloat16_training_runs_under_autocast(transformers_installed, demos, tmp_path):
    train.main(["--suite", "metaworld", "--data", demos, "--arch", "gpt2", *TINY, "--dtype", "bfloat16",
                "--out", str(tmp_path / "bf16"), "--state", str(tmp_path / "bf.pt")])
    rec = json.loads((tmp_path / "bf16" / "config.json").read_text())["record"]
    assert rec["hyper"]["dtype"] == "bfloat16" and np.isfinite(rec["history"][-1]["val_loss"])


def test_distillation_from_an_hf_teacher(hf_ckpt, tmp_path):
    teacher, tok, _, _ = load_checkpoint(hf_ckpt)
    from models.synthetic import random_prefix
    data = {k: v.numpy() for k, v in random_prefix(teacher.cfg, 48, seed=0).items()}
    data.update(actions=np.random.default_rng(0).uniform(-1, 1, (48, 4, 4)), demo=np.arange(48) // 8,
                task=np.array(["reach"] * 48))
    gt = torch.as_tensor(tok.encode(data["actions"]).reshape(48, -1))
    idx = np.arange(48)
    traj = load_trajectories(collect_trajectories(teacher, tok, data, gt, idx, tmp_path / "t.h5", batch=16))
    # every trajectory ends at the teacher's fixed point, which is its greedy AR output
    from decoders import get_decoder
    from models.prefix import to_prefix
    ar = get_decoder("ar").run(teacher, to_prefix({k: data[k] for k in ("instruction", "state", "proprio")}))[0]
    assert np.array_equal(traj["fixed_point"], ar.tokens.numpy())
    rec = train_student(hf_ckpt, tmp_path / "student", data, traj, idx, steps=4, batch=8, lr=1e-3, w=1.0,
                        labels="mixed", consistency=True, delta_q=0.9, seed=0, record_extra={})
    student = load_checkpoint(tmp_path / "student")[0]
    assert student.is_hf and rec["val_jacobi_passes"]["student"] > 0
    assert all(m.p == 0.0 for m in student.modules() if isinstance(m, torch.nn.Dropout))


def test_bench_run_takes_an_hf_checkpoint_path(hf_ckpt, tmp_path):
    out = tmp_path / "run"
    rc = bench_run.main(["--suite", "metaworld", "--workers", "1", "--no-plots", "--tasks", "reach", "--episodes", "1",
                         "--methods", f"ar@{hf_ckpt}", f"jacobi@{hf_ckpt}", f"fastv(k=1,ratio=0.5)@{hf_ckpt}",
                         "--check-ar", "--out", str(out)])
    assert rc == 0
    decs = pd.read_parquet(out / "decodes.parquet")
    j = decs[decs.method.str.startswith("jacobi")]
    assert len(j) > 0 and (j.agreement_ar == 1.0).all() and (decs.non_action == 0).all()
    assert json.loads((out / "meta.json").read_text())["config"]["device"] == "cpu"
    rc = bench_run.main(["--suite", "metaworld", "--workers", "1", "--tasks", "reach", "--episodes", "1", "--methods",
                         f"ar@{hf_ckpt}", f"jacobi@{hf_ckpt}", f"fastv(k=1,ratio=0.5)@{hf_ckpt}", "--out", str(out),
                         "--resume", "--dtype", "bfloat16"])
    assert rc == 2                                        # one run, one dtype: its rows must compare
    out2 = tmp_path / "vocab"
    rc = bench_run.main(["--suite", "metaworld", "--workers", "1", "--no-plots", "--tasks", "reach", "--episodes", "1",
                         "--methods", f"ar@{hf_ckpt}", "--action-space", "vocab", "--out", str(out2)])
    assert rc == 0
    decs = pd.read_parquet(out2 / "decodes.parquet")
    assert (decs.non_action >= 0).all() and decs.non_action.sum() > 0       # random weights: text ids win often


@pytest.mark.parametrize("args, needle", [
    (["--device", "tpu"], "--device 'tpu' is unknown; valid: cpu, cuda"),
    (["--dtype", "half"], "--dtype 'half' is unknown; valid: float32, bfloat16, float16"),
    (["--action-space", "logits"], "valid: bins, vocab"),
    (["--action-space", "vocab", "--model", "teacher"], "not a `transformers` checkpoint; valid: --action-space bins"),
])
def test_bench_run_errors(args, needle, capsys):
    assert bench_run.main(["--suite", "metaworld", "--workers", "1", *args]) == 2
    assert needle.replace("; valid:", " — valid:") in capsys.readouterr().err     # common.cli's one format


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_bench_run_refuses_cuda_without_one(capsys):
    assert bench_run.main(["--suite", "metaworld", "--workers", "1", "--device", "cuda"]) == 2
    assert "sees no CUDA device here — valid: cpu" in capsys.readouterr().err


def test_micro_hf_reports_block_costs_and_refuses_fastv_on_sdpa(transformers_installed, tmp_path, capsys):
    micro.main(["--hf", "gpt2", "--size", "tiny", "--chunk", "1", "--action-dim", "4", "--prefixes", "1",
                "--repeats", "1", "--warmup", "1", "--block-repeats", "1", "--methods", "ar,jacobi",
                "--out", str(tmp_path)])
    rep = json.loads((tmp_path / "micro.json").read_text())
    assert len(rep["block_costs_s"]) == 4 and {r["method"] for r in rep["methods"]} == {"ar", "jacobi"}
    capsys.readouterr()
    assert micro.main(["--hf", "llama", "--size", "tiny", "--methods", "ar,fastv:k=1,ratio=0.5"]) == 2
    assert "'sdpa' attention does not return" in capsys.readouterr().err
    assert micro.main(["--hf", "llama", "--size", "3m"]) == 2
    assert "unknown HF model size" in capsys.readouterr().err
