"""Camera tokens (issue 27's groundwork): the conv image encoder keeps one token per patch in its place, every
decoder stays exact on it, bad configs are refused; the random-shift augmentation crops a padded frame."""
import numpy as np
import pytest
import torch

from decoders import get_decoder
from training.data import random_shift
from models.synthetic import random_model, random_prefix
from models.transformer import ConvStem


def test_conv_tokens_are_the_linear_patches_count_and_keep_their_place():
    lin = random_model("tiny", 0.02, seed=0, image_size=32, patch=8)
    conv = random_model("tiny", 0.02, seed=0, image_size=32, patch=8, image_encoder="conv")
    assert conv.cfg.n_image_tokens == lin.cfg.n_image_tokens == 16
    assert conv.cfg.prefix_len == lin.cfg.prefix_len
    stem = ConvStem(8, 32).eval()
    x = torch.rand(1, 3, 32, 32) * 2 - 1
    y = x.clone()
    y[:, :, 24:, 24:] = -x[:, :, 24:, 24:]               # change the bottom-right patch only
    with torch.no_grad():
        a, b = stem(x), stem(y)
    changed = (a - b).abs().amax(-1)[0].view(4, 4) > 0
    assert changed[3, 3] and not changed[:2].any() and not changed[:, :2].any()   # far tokens untouched


@pytest.mark.parametrize("seed", range(3))
def test_decoders_stay_exact_on_conv_image_tokens(seed):
    m = random_model("tiny", 0.3, seed=seed, dtype=torch.float64, image_size=16, patch=4, image_encoder="conv")
    pre = random_prefix(m.cfg, 4, seed)
    ar, _, _ = get_decoder("ar").run(m, pre)
    ja, _, _ = get_decoder("jacobi").run(m, pre, seed=seed)
    fv, _, _ = get_decoder("fastv").run(m, pre, k=1, ratio=0.0)
    assert torch.equal(ja.tokens, ar.tokens) and torch.equal(fv.tokens, ar.tokens)


@pytest.mark.parametrize("encoder", ["linear", "conv"])
def test_wrist_camera_tokens_follow_the_agent_view_and_stay_exact(encoder):
    m = random_model("tiny", 0.3, seed=1, dtype=torch.float64, image_size=16, wrist_size=8, patch=4,
                     image_encoder=encoder)
    assert m.cfg.n_image_tokens == 16 + 4
    pre = random_prefix(m.cfg, 3, 0)
    assert pre["wrist_image"].shape == (3, 8, 8, 3)
    ar, _, _ = get_decoder("ar").run(m, pre)
    ja, _, _ = get_decoder("jacobi").run(m, pre)
    assert torch.equal(ja.tokens, ar.tokens)
    other = dict(pre, wrist_image=255 - pre["wrist_image"])          # the wrist frame is read: outputs move
    with torch.no_grad():
        a, b = m.embed_prefix(pre), m.embed_prefix(other)
    moved = (a - b).abs().amax(-1)[0] > 0
    wrist = slice(m.cfg.instr_len + m.cfg.n_state_tokens + 16, m.cfg.perception.stop)
    assert moved[wrist].all() and not moved[:wrist.start].any() and not moved[wrist.stop:].any()
    with pytest.raises(ValueError, match="wrist_image is \\(4, 4\\), model expects 8x8"):
        m.embed_prefix(dict(pre, wrist_image=pre["wrist_image"][:, :4, :4]))


def test_bad_image_encoder_configs_are_refused():
    with pytest.raises(ValueError, match="unknown image_encoder 'vit'; valid: linear, conv"):
        random_model("tiny", image_size=16, patch=4, image_encoder="vit")
    with pytest.raises(ValueError, match="not a multiple of patch"):
        random_model("tiny", image_size=20, patch=8)
    with pytest.raises(ValueError, match="beside the agent view; valid: image_size > 0"):
        random_model("tiny", wrist_size=16)
    with pytest.raises(ValueError, match="power of 2"):
        random_model("tiny", image_size=24, patch=6, image_encoder="conv")


def test_random_shift_crops_the_edge_padded_frame():
    g = torch.Generator().manual_seed(0)
    frames = np.random.default_rng(0).integers(0, 256, (16, 12, 12, 3), dtype=np.uint8)
    assert random_shift(frames, 0, g) is frames
    out = random_shift(frames, 2, g)
    assert out.shape == frames.shape and out.dtype == np.uint8
    padded = np.pad(frames, ((0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
    offsets = []
    for i in range(16):
        hits = [(y, x) for y in range(5) for x in range(5) if np.array_equal(padded[i, y:y + 12, x:x + 12], out[i])]
        assert hits, f"frame {i} is not a crop of its padded frame"
        offsets.append(hits[0])
    assert len(set(offsets)) > 4                         # offsets drawn per frame, not one for the batch


def test_object_probe_reads_occupied_slots_and_learns_poses_from_tokens():
    from training.aux_objects import ObjectProbe
    torch.manual_seed(0)
    objects = torch.zeros(64, 3, 5)
    objects[:, :2, 0] = torch.tensor([3.0, 7.0])                  # two occupied slots, the third empty
    objects[:, :2, 1:] = torch.randn(64, 2, 4)
    probe = ObjectProbe.fit(16, objects.numpy())
    assert torch.allclose(probe.mean, objects[:, :2, 1:].reshape(-1, 4).mean(0).double().float(), atol=1e-5)
    # an empty slot's numbers never count: garbage there leaves the loss unchanged
    tokens = torch.randn(64, 6, 16)
    noisy = objects.clone()
    noisy[:, 2, 1:] = 1e6
    assert probe.loss(tokens, noisy).item() == pytest.approx(probe.loss(tokens, objects).item())
    # tokens that hold the poses linearly: the probe learns to read them
    w = torch.randn(8, 16)
    tokens = torch.cat([objects[:, :2, 1:].reshape(64, 1, 8) @ w, torch.randn(64, 5, 16)], 1)
    opt = torch.optim.Adam(probe.parameters(), lr=1e-2)
    first = probe.loss(tokens, objects).item()
    for _ in range(300):
        opt.zero_grad()
        loss = probe.loss(tokens, objects)
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    with pytest.raises(ValueError, match="no occupied object slot"):
        ObjectProbe.fit(16, np.zeros((4, 3, 5), dtype=np.float32))
