"""The world model: its image scores, resumable training, the encoders a user can bring, a shared codec trained
once, open-loop rollouts, checkpoints picked on validation, a shuffled-action control that a model which uses its
actions beats, and a tiny end-to-end `train_world_models` on real runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the world model needs the extra 'learn' (torch)")
pytest.importorskip("pytorch_msssim", reason="the world model needs the extra 'learn' (pytorch-msssim)")
torch.set_num_threads(1)  # one thread is 3-5x faster than two on a shared 2-core machine

from ive.downstream import DownstreamError, EncoderConfig, WMConfig  # noqa: E402
from ive.downstream.data import TransitionSet  # noqa: E402
from ive.downstream.encoder import ActionSpots, Codec, DinoV2Encoder, PatchEncoder, load_codec, shared_codec  # noqa: E402
from ive.downstream.quality import LPIPS, changed_mask, masked_ssim, ssim, ssim_map  # noqa: E402
from ive.downstream.training import train  # noqa: E402
from ive.downstream.wm import (  # noqa: E402
    ViTPredictor,
    evaluate_world_model,
    rollout,
    split_train_val,
    train_world_model,
    train_world_models,
)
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


# --- a toy world: one block moved between cells of the token grid, seen through an exact codec -----------------


def overhead_spots() -> ActionSpots:
    """A camera 1 m above (0.5, 0) looking down: workspace x to rows, y to columns, 256 pixels per metre."""
    pose = np.array([[0.0, 1, 0, 0.5], [1, 0, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]])
    return ActionSpots(np.array([[256.0, 0, 128], [0, 256, 64], [0, 0, 1]]), pose, (128, 256))


class _CellColours(torch.nn.Module):
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(images, 16).flatten(2).transpose(1, 2)


class _Cells(torch.nn.Module):
    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return tokens.transpose(1, 2).reshape(len(tokens), 3, 8, 16).repeat_interleave(16, 2).repeat_interleave(16, 3)


def cell_codec() -> Codec:
    """Tokens are each 16 x 16 cell's colour: decoding them is exact on frames made of whole cells."""
    return Codec(_CellColours(), _Cells(), overhead_spots(), "toy", 3)


def block_world(sequences: int, length: int, seed: int) -> TransitionSet:
    """`sequences` chains of `length` pick-places, each moving one coloured block to another cell of the grid."""
    rng = np.random.default_rng(seed)
    before, after, actions, ids = [], [], [], []

    def frame(cell: tuple[int, int], colour: np.ndarray) -> np.ndarray:
        image = np.full((128, 256, 3), 128, np.uint8)
        image[16 * cell[0] : 16 * cell[0] + 16, 16 * cell[1] : 16 * cell[1] + 16] = colour
        return image

    def centre(cell: tuple[int, int]) -> tuple[float, float]:
        return 0.25 + (cell[0] + 0.5) / 16, -0.5 + (cell[1] + 0.5) / 16

    for sequence in range(sequences):
        colour = rng.integers(0, 256, 3)
        cell = (int(rng.integers(8)), int(rng.integers(16)))
        for _ in range(length):
            target = (int(rng.integers(8)), int(rng.integers(16)))
            before.append(frame(cell, colour))
            after.append(frame(target, colour))
            actions.append((*centre(cell), *centre(target), 0.0))
            ids.append(sequence)
            cell = target
    n = len(actions)
    return TransitionSet(
        "blocks", "top", np.stack(before), np.stack(after), np.array(actions, np.float32), [""] * n,
        np.zeros(n, np.uint64), np.array(ids), np.ones(n, bool),
    )  # fmt: skip


def toy_config(**changes) -> WMConfig:
    sizes = {"depth": 2, "heads": 2, "head_dim": 16, "mlp_dim": 64, "dropout": 0.0, "predictor_steps": 300}
    sizes.update(predictor_batch=8, predictor_lr=1e-3, validate_every=50, checkpoint_every=50)
    return WMConfig.tiny(**{**sizes, **changes})


@pytest.fixture(scope="module")
def trained_toy(tmp_path_factory):
    codec = cell_codec()
    torch.manual_seed(0)
    model, info = train_world_model(
        block_world(30, 6, seed=0), block_world(6, 6, seed=1), codec, toy_config(),
        tmp_path_factory.mktemp("toy"), seed=0,
    )  # fmt: skip
    return codec, model, info


@pytest.mark.slow
def test_a_model_that_uses_its_actions_beats_copying_and_the_shuffled_action_control(trained_toy):
    codec, model, _ = trained_toy
    scores = evaluate_world_model(model, codec, block_world(10, 4, seed=2), toy_config(), horizons=(1, 2), seed=0)
    one = scores["horizons"]["1"]
    assert scores["transitions"] == 40 and one["chains"] == 40 and scores["horizons"]["2"]["chains"] == 30
    assert one["skill"] > 0.3  # the block leaves the pick cell and appears at the place cell
    assert one["shuffled_skill"] < one["skill"] - 0.2  # without its actions it cannot know where the block goes
    assert one["skill"] == pytest.approx(1 - one["pred_token_mse"] / one["copy_token_mse"])
    assert one["pred_ssim_changed"] > one["shuffled_ssim_changed"]
    assert one["pred_ssim_changed"] > one["copy_ssim_changed"]
    assert one["ceiling_ssim_changed"] == pytest.approx(1.0)  # the cell codec is exact
    assert one["pred_lpips"] == "n/a: no weights"
    json.dumps(scores)  # plain data


@pytest.mark.slow
def test_a_rollout_feeds_the_predictions_back_and_one_step_is_the_predictor(trained_toy):
    codec, model, _ = trained_toy
    test = codec.encode_set(block_world(4, 3, seed=3))
    first, actions, spots = test.before[0::3], test.actions.reshape(4, 3, 5), test.spots.reshape(4, 3, 128, 2)
    with torch.no_grad():
        one = model(first, actions[:, 0], spots[:, 0])
        two = model(one, actions[:, 1], spots[:, 1])
    assert torch.allclose(rollout(model, first, actions[:, :1], spots[:, :1]), one)
    assert torch.allclose(rollout(model, first, actions[:, :2], spots[:, :2]), two)
    # the h=2 score is each chain's second predicted step against the true tokens two interactions on
    scores = evaluate_world_model(model, codec, test.source, toy_config(), horizons=(2,))["horizons"]["2"]
    starts = test.source.chains(2)
    assert scores["chains"] == len(starts) == 8  # two chains of two in each sequence of three
    with torch.no_grad():
        second = model(model(test.before[starts], test.actions[starts], test.spots[starts]),
                       test.actions[starts + 1], test.spots[starts + 1])  # fmt: skip
    expected = ((second - test.after[starts + 1]) ** 2).mean().item()
    assert scores["pred_token_mse"] == pytest.approx(expected, rel=1e-5)
    assert codec.encode_set(test.source) is test  # each set is encoded once


@pytest.mark.slow
def test_the_checkpoint_kept_is_the_step_of_lowest_validation_loss(trained_toy, tmp_path):
    codec, model, info = trained_toy
    steps = [step for step, _ in info["validation"]]
    assert steps == [0, 50, 100, 150, 200, 250, 300]  # step 0 is the identity: copying
    losses = dict(info["validation"])
    assert losses[0] == pytest.approx(info["validation_copy_mse"], rel=1e-5)
    assert info["best_step"] == min(losses, key=losses.get)
    val = codec.encode_set(block_world(6, 6, seed=1))
    with torch.no_grad():
        predicted = model(val.before, val.actions, val.spots)
    assert ((predicted - val.after) ** 2).mean().item() == pytest.approx(losses[info["best_step"]], rel=1e-4)

    # on a validation set where nothing moves, every step of training is worse than the identity it started from
    still = block_world(6, 6, seed=1)
    still.after = still.before.copy()
    config = toy_config(predictor_steps=100)
    copying, kept = train_world_model(block_world(30, 6, seed=0), still, codec, config, tmp_path / "w", seed=0)
    assert kept["best_step"] == 0 and kept["best_validation_mse"] == 0.0  # the model handed back copies
    data = codec.encode_set(still)
    with torch.no_grad():
        assert torch.equal(copying(data.before, data.actions, data.spots), data.before)
    again, rerun = train_world_model(block_world(30, 6, seed=0), still, codec, config, tmp_path / "w", seed=0)
    assert rerun["resumed_from"] == 100 and rerun["validation"] == kept["validation"]  # finished: loaded


def test_a_split_holds_out_whole_blocks_and_no_chain_crosses_a_gap():
    data = block_world(4, 20, seed=4)
    train_set, val_set = split_train_val(data, 0.25, 5, seed=0)
    assert len(train_set) + len(val_set) == 80 and len(val_set) == 20  # 4 of 16 blocks of 5
    again, _ = split_train_val(data, 0.25, 5, seed=0)
    assert np.array_equal(again.actions, train_set.actions)  # seeded
    for part in (train_set, val_set):
        for start in part.chains(2):  # consecutive rows of one id follow each other in time
            assert np.array_equal(part.after[start], part.before[start + 1])
    with pytest.raises(DownstreamError, match="too few"):
        split_train_val(block_world(1, 3, seed=0), 0.2, 5, seed=0)


def test_the_codec_is_trained_once_and_shared(tmp_path):
    pool = block_world(3, 3, seed=5)
    config = WMConfig.tiny(encoder=EncoderConfig(token_dim=8, steps=3, batch_size=2))
    first = shared_codec(pool, config, tmp_path, spots=overhead_spots())
    second = shared_codec(pool, config, tmp_path, spots=overhead_spots())  # loaded from tmp_path/codec.pt
    for a, b in zip(first.encoder.state_dict().values(), second.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert first.info["frames"] == 3 + 9  # each sequence's first view, then every view after
    encoded = first.encode_set(pool)
    assert torch.equal(encoded.before[1:3], encoded.after[0:2])  # a view seen twice is encoded once
    reloaded = load_codec(tmp_path).encode_set(pool)  # another process: the tokens come from tmp_path/tokens
    assert reloaded.file == encoded.file and len(list((tmp_path / "tokens").iterdir())) == 1
    assert torch.equal(reloaded.after, encoded.after)
    with pytest.raises(DownstreamError, match="another pool or configuration"):
        shared_codec(pool, WMConfig.tiny(encoder=EncoderConfig(token_dim=8, steps=4)), tmp_path, spots=overhead_spots())
    other_camera = ActionSpots(np.eye(3) * 100, np.eye(4), (128, 256))
    with pytest.raises(DownstreamError, match="another camera"):
        shared_codec(pool, config, tmp_path, spots=other_camera)


def test_a_users_dinov2_stays_frozen_and_only_the_decoder_learns_the_pool(tmp_path):
    torch.manual_seed(0)
    dinov2 = DinoV2Encoder(width=32, depth=1, heads=1)
    torch.save(dinov2.state_dict(), tmp_path / "dinov2.pth")
    encoder = EncoderConfig(kind="dinov2", weights=str(tmp_path / "dinov2.pth"), steps=2, batch_size=2)
    codec = shared_codec(block_world(2, 2, seed=6), WMConfig.tiny(encoder=encoder), tmp_path, spots=overhead_spots())
    assert codec.kind == "dinov2" and codec.token_dim == 32 and codec.info["decoder_steps"] == 2
    for name, weights in dinov2.state_dict().items():
        assert torch.equal(weights, codec.encoder.state_dict()[name])
    tokens = codec.encode(block_world(1, 1, seed=7).before)
    assert tokens.shape == (1, 128, 32) and codec.decode(tokens).shape == (1, 3, 128, 256)
    assert load_codec(tmp_path).kind == "dinov2"  # reloads the user's checkpoint


# --- end to end -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("wm-runs")
    dirs = []
    for method in ("random", "ive"):
        out = root / method
        explore(config_for(method, steps=30, episode_length=15, seed=0, save_frames=False), out)  # frames rendered
        dirs.append(out)
    return dirs


@pytest.mark.slow
def test_tiny_world_models_share_one_codec_write_their_table_and_resume(runs, tmp_path):
    config = WMConfig.tiny()
    result = train_world_models(runs, tmp_path / "wm", config)
    rows = {row["method"]: row for row in result.rows}
    assert set(rows) == {"random", "ive"}
    budget = result.shared["budget"]
    assert all(row["budget"] == budget for row in rows.values())  # equal data for every explorer
    assert len(list((tmp_path / "wm").rglob("codec.pt"))) == 1  # one codec for both
    for row in rows.values():
        one = row["test"]["horizons"]["1"]
        assert row["skill"] == one["skill"] == pytest.approx(1 - one["pred_token_mse"] / one["copy_token_mse"])
        assert 0 < one["copy_ssim"] <= 1 and 0 < one["ceiling_ssim"] <= 1
        assert one["copy_ssim_changed"] < one["copy_ssim"]  # copying is worst where the scene changed
        assert np.isfinite([one["shuffled_skill"], one["pred_psnr"]]).all()
        assert row["test"]["horizons"]["2"]["chains"] > 0
        training = row["training"]
        assert training["train_transitions"] + training["validation_transitions"] == budget
    # the copy and ceiling scores depend on the test set only: the same for every explorer
    assert rows["random"]["copy_ssim_changed"] == rows["ive"]["copy_ssim_changed"]
    assert rows["random"]["ceiling_ssim"] == rows["ive"]["ceiling_ssim"]
    assert result.figure.read_bytes()[:4] == b"\x89PNG"
    table = result.table.read_text()
    assert "random seed 0" in table and "token skill h=1 (shuffled)" in table

    again = train_world_models(runs, tmp_path / "wm", config)  # finished: loads everything, trains nothing
    assert [r["skill"] for r in again.rows] == [r["skill"] for r in result.rows]
    assert json.loads((tmp_path / "wm" / "wm_results.json").read_text())["rows"][0]["label"] == "random seed 0"
    with pytest.raises(DownstreamError, match="another world-model job"):
        train_world_models(runs, tmp_path / "wm", WMConfig.tiny(predictor_steps=61))
