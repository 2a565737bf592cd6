"""The world model: its image scores, resumable training, the encoders a user can bring, and a tiny end-to-end
training that must beat copying the frame before on the tokens of the held-out transitions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the world model needs the extra 'learn' (torch)")
pytest.importorskip("pytorch_msssim", reason="the world model needs the extra 'learn' (pytorch-msssim)")
torch.set_num_threads(1)  # one thread is 3-5x faster than two on a shared 2-core machine

from ive.downstream import DownstreamError, WMConfig  # noqa: E402
from ive.downstream.encoder import DinoV2Encoder, PatchEncoder  # noqa: E402
from ive.downstream.quality import LPIPS, changed_mask, masked_ssim, ssim, ssim_map  # noqa: E402
from ive.downstream.training import train  # noqa: E402
from ive.downstream.wm import ViTPredictor, train_world_models  # noqa: E402
from ive.methods import config_for, explore  # noqa: E402


def scene(seed: int = 0) -> torch.Tensor:
    """A (1, 3, 64, 96) table-coloured image with a few coloured squares."""
    g = torch.Generator().manual_seed(seed)
    image = torch.full((1, 3, 64, 96), 0.6)
    for _ in range(3):
        r, c = torch.randint(0, 48, (1,), generator=g).item(), torch.randint(0, 80, (1,), generator=g).item()
        image[0, :, r : r + 14, c : c + 14] = torch.rand(3, 1, 1, generator=g)
    return image


def test_the_ssim_map_averages_to_pytorch_msssim_ssim():
    x, y = scene(0), scene(0).roll(5, dims=3) * 0.9
    assert ssim_map(x, y).mean().item() == pytest.approx(ssim(x, y).item(), abs=1e-5)


def test_ssim_over_the_changed_pixels_is_where_copying_loses():
    before = scene(1)
    after = before.clone()
    after[0, :, 40:54, 60:74] = torch.tensor([0.9, 0.1, 0.1]).view(3, 1, 1)  # an object put down
    mask = changed_mask(before, after)
    assert 0 < mask.float().mean() < 0.2
    assert ssim(before, after).item() > 0.8  # copying scores well on the whole frame...
    assert masked_ssim(before, after, mask).item() < 0.6  # ...and badly where the scene changed
    assert masked_ssim(after, after, mask).item() == pytest.approx(1.0)


def test_an_interrupted_training_resumes_to_the_same_weights(tmp_path):
    config = WMConfig.tiny(depth=1, dropout=0.1)

    def setup():
        torch.manual_seed(0)
        model = ViTPredictor(8, 6, config)
        torch.nn.init.normal_(model.head.weight, std=0.1)  # not the identity start: give dropout work to do
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
        data = torch.randn(5, 16, 6, 8, generator=torch.Generator().manual_seed(1))

        def loss_at(step: int) -> torch.Tensor:
            tokens = data[step % 5]
            return ((model(tokens, torch.zeros(16, 5), torch.zeros(16, 6, 2)) - tokens.flip(1)) ** 2).mean()

        return model, optimizer, loss_at

    model, optimizer, loss_at = setup()
    straight = train("s", {"m": model}, optimizer, 12, loss_at, tmp_path / "straight.ckpt", every=4)
    reference = [p.detach().clone() for p in model.parameters()]

    model, optimizer, loss_at = setup()

    def interrupted(step: int) -> torch.Tensor:
        if step == 7:
            raise KeyboardInterrupt
        return loss_at(step)

    with pytest.raises(KeyboardInterrupt):
        train("s", {"m": model}, optimizer, 12, interrupted, tmp_path / "resumed.ckpt", every=4)
    assert torch.load(tmp_path / "resumed.ckpt", weights_only=False)["step"] == 7  # saved on the way out
    model, optimizer, loss_at = setup()
    resumed = train("s", {"m": model}, optimizer, 12, loss_at, tmp_path / "resumed.ckpt", every=4)
    assert resumed.resumed_from == 7 and resumed.losses == pytest.approx(straight.losses)
    for a, b in zip(reference, model.parameters(), strict=True):
        assert torch.equal(a, b.detach())


def test_a_dinov2_checkpoint_in_metas_layout_gives_tokens_on_the_same_grid(tmp_path):
    torch.manual_seed(0)
    small = DinoV2Encoder(width=64, depth=2, heads=1)
    path = tmp_path / "dinov2.pth"
    torch.save(small.state_dict(), path)
    loaded = DinoV2Encoder.from_checkpoint(path)
    tokens = loaded(torch.rand(2, 3, 128, 256))
    assert tokens.shape == (2, 128, 64)
    assert PatchEncoder(16)(torch.rand(1, 3, 128, 256)).shape == (1, 128, 16)  # the same 8 x 16 grid
    torch.save({"not": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(DownstreamError, match="not a DINOv2"):
        DinoV2Encoder.from_checkpoint(tmp_path / "other.pth")


def test_lpips_loads_torchvision_vgg16_and_lpips_linear_weights(tmp_path):
    torch.manual_seed(0)
    vgg = {f"features.{k}": v for k, v in _vgg_features().state_dict().items()}
    linear = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, c in enumerate((64, 128, 256, 512, 512))}
    torch.save(vgg, tmp_path / "vgg16.pth")
    torch.save(linear, tmp_path / "vgg.pth")
    lpips = LPIPS(tmp_path / "vgg16.pth", tmp_path / "vgg.pth")
    x, y = scene(2), scene(3)
    assert lpips(x, x).item() == pytest.approx(0.0, abs=1e-6)
    assert lpips(x, y).item() > 0
    with pytest.raises(DownstreamError, match="do not fit"):
        LPIPS(tmp_path / "vgg.pth", tmp_path / "vgg.pth")


def _vgg_features() -> torch.nn.Sequential:
    layers, channels = [], 3
    for item in (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512):
        if item == "M":
            layers.append(torch.nn.MaxPool2d(2))
        else:
            layers += [torch.nn.Conv2d(channels, item, 3, padding=1), torch.nn.ReLU()]
            channels = item
    return torch.nn.Sequential(*layers)


# --- end to end -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("wm-runs")
    dirs = []
    for method, steps in (("random", 40), ("ive", 30)):
        out = root / method
        explore(config_for(method, steps=steps, seed=2, save_frames=False), out)  # frames rendered from poses
        dirs.append(out)
    return dirs


@pytest.mark.slow
def test_a_tiny_world_model_beats_copying_the_frame_before_and_resumes(runs, tmp_path):
    config = WMConfig.tiny(predictor_steps=200)
    result = train_world_models(runs, tmp_path / "wm", config)
    rows = {row["method"]: row for row in result.rows}
    assert set(rows) == {"random", "ive"}
    budget = result.shared["budget"]
    assert all(row["budget"] == budget for row in rows.values())  # equal data for every explorer
    for row in rows.values():
        assert 0 < row["copy_ssim"] <= 1 and 0 < row["pred_ssim"] <= 1 and 0 < row["ceiling_ssim"] <= 1
        assert row["copy_ssim_changed"] < row["copy_ssim"]  # copying is worst where the scene changed
        assert row["pred_lpips"] == "n/a: no weights"
        assert row["skill"] == pytest.approx(1 - row["pred_token_mse"] / row["copy_token_mse"])
    assert rows["random"]["skill"] > 0  # the predictor moved the tokens towards the true next frame
    assert result.figure.read_bytes()[:4] == b"\x89PNG"
    assert "random seed 2" in result.table.read_text()

    again = train_world_models(runs, tmp_path / "wm", config)  # finished: loads the checkpoints, trains nothing
    assert [r["pred_ssim"] for r in again.rows] == pytest.approx([r["pred_ssim"] for r in result.rows])
    assert json.loads((tmp_path / "wm" / "wm_results.json").read_text())["rows"][0]["label"] == "random seed 2"
    with pytest.raises(DownstreamError, match="another world-model job"):
        train_world_models(runs, tmp_path / "wm", WMConfig.tiny(predictor_steps=201))
    assert np.isfinite([r["pred_psnr"] for r in result.rows]).all()
