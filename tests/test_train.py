"""Tests of cubeseg.segmentation.model and cubeseg.segmentation.train: offline weights, tiny real trainings, checkpoints."""

from __future__ import annotations

import csv
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from segmentation_helpers import write_photo_set

from cubeseg.errors import ConfigError, FormatError, WeightsUnavailableError
from cubeseg.segmentation.dataset import build_dataset
from cubeseg.segmentation.model import create_model, imagenet_weights_cache_path
from cubeseg.segmentation.train import LOG_COLUMNS, TrainSettings, load_model, train_model

TINY = {"encoder": "resnet18", "decoder_channels": (16, 8, 8, 4, 4), "train_size": 64}


@pytest.fixture()
def offline(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Hermetic caches in tmp_path, offline flags, and any socket connection fails the test."""
    cache = tmp_path / "hf-cache"
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf-home"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch-home"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")

    def no_network(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    return cache


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("train")
    photos = write_photo_set(root / "photos", n=8, seed=1)
    build_dataset(photos, root / "ds", augment=True, seed=0)
    return root / "ds"


@pytest.fixture(scope="module")
def trained(tiny_dataset: Path) -> tuple[Path, dict]:
    out = tiny_dataset.parent / "models"
    result = train_model(
        tiny_dataset,
        out / "tiny.pt",
        TrainSettings(
            **TINY, epochs=3, batch_size=8, learning_rate=0.01, val_fraction=0.25, seed=0
        ),
        threads=2,
        log_csv=out / "tiny.log.csv",
        curve_png=out / "tiny.curve.png",
    )
    return out, result


def test_imagenet_weights_not_cached_fail_at_once(offline: Path) -> None:
    expected = imagenet_weights_cache_path("resnet18")
    assert str(expected).startswith(str(offline))
    with pytest.raises(WeightsUnavailableError, match="not in the local cache") as err:
        create_model("resnet18", "imagenet", TINY["decoder_channels"])
    assert str(expected) in str(err.value)
    assert "encoder_weights to the file's path" in str(err.value)
    assert not offline.exists()  # nothing was downloaded or created


def test_imagenet_weights_in_cache_are_used(offline: Path) -> None:
    from safetensors.torch import save_file

    torch.manual_seed(5)
    donor = create_model("resnet18", None, TINY["decoder_channels"]).encoder.state_dict()
    path = imagenet_weights_cache_path("resnet18")
    path.parent.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in donor.items()}, str(path))
    torch.manual_seed(6)
    model = create_model("resnet18", "imagenet", TINY["decoder_channels"])
    for k, v in model.encoder.state_dict().items():
        assert torch.equal(v, donor[k]), k


def test_local_weights_file_loads(offline: Path, tmp_path: Path) -> None:
    torch.manual_seed(1)
    donor = create_model("resnet18", None, TINY["decoder_channels"]).encoder.state_dict()
    # a torchvision-style file: extra classifier keys are dropped
    state = dict(donor) | {"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}
    torch.save(state, tmp_path / "resnet18-local.pth")
    torch.manual_seed(2)
    model = create_model("resnet18", str(tmp_path / "resnet18-local.pth"), TINY["decoder_channels"])
    fresh = create_model("resnet18", None, TINY["decoder_channels"])
    for k, v in model.encoder.state_dict().items():
        assert torch.equal(v, donor[k]), k
    assert not torch.equal(
        fresh.encoder.state_dict()["conv1.weight"], donor["conv1.weight"]
    )  # the file, not the seed, set the weights


def test_bad_weights_files_are_refused(offline: Path, tmp_path: Path) -> None:
    with pytest.raises(WeightsUnavailableError, match="does not exist"):
        create_model("resnet18", str(tmp_path / "missing.pth"))
    torch.save({"conv1.weight": torch.zeros(3, 3)}, tmp_path / "wrong.pth")
    with pytest.raises(WeightsUnavailableError, match="does not fit encoder 'resnet18'"):
        create_model("resnet18", str(tmp_path / "wrong.pth"))


def test_unknown_encoder_lists_valid_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown encoder 'resnet19'.*resnet18.*vgg16"):
        create_model("resnet19")
    with pytest.raises(ConfigError, match="decoder_channels"):
        create_model("resnet18", decoder_channels=())


def test_model_output_shape() -> None:
    model = create_model(**{k: TINY[k] for k in ("encoder", "decoder_channels")}).eval()
    with torch.no_grad():
        assert model(torch.zeros(2, 3, 64, 96)).shape == (2, 1, 64, 96)


def test_training_loss_falls_and_logs(trained: tuple[Path, dict]) -> None:
    out, result = trained
    hist = result["history"]
    assert len(hist) == 3
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    with open(out / "tiny.log.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == LOG_COLUMNS
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert np.allclose(
        [float(r["train_loss"]) for r in rows], [h["train_loss"] for h in hist], rtol=1e-4
    )
    assert all(0.0 <= float(r["val_iou"]) <= 1.0 for r in rows)
    best = max(range(3), key=lambda i: (hist[i]["val_iou"], -i)) + 1
    assert result["best_epoch"] == best
    ckpt = torch.load(out / "tiny.pt", weights_only=True)
    assert ckpt["settings"]["best_epoch"] == best
    assert ckpt["settings"]["best_val_iou"] == pytest.approx(hist[best - 1]["val_iou"])
    with Image.open(out / "tiny.curve.png") as im:
        assert im.format == "PNG" and im.size[0] > 100


def test_validation_split_is_by_source_photo(
    trained: tuple[Path, dict], tiny_dataset: Path
) -> None:
    _, result = trained
    # 8 photos, val_fraction 0.25 -> 2 held-out photos: their 12 copies never train,
    # and only their 2 originals validate
    assert len(result["val_photos"]) == 2
    assert result["n_val"] == 2
    assert result["n_train"] == 48 - 12


def test_checkpoint_round_trip(trained: tuple[Path, dict]) -> None:
    out, _ = trained
    ckpt = torch.load(out / "tiny.pt", weights_only=True)
    s = ckpt["settings"]
    assert s["arch"] == "Unet" and s["encoder"] == "resnet18"
    assert s["decoder_channels"] == [16, 8, 8, 4, 4] and s["train_size"] == 64
    assert s["in_channels"] == 3 and s["classes"] == 1
    assert s["normalization"]["mean"] == pytest.approx([0.485, 0.456, 0.406])
    assert ckpt["dataset"] == "ds" and ckpt["cubeseg_version"]
    model, settings = load_model(out / "tiny.pt")
    assert not model.training and settings["train_size"] == 64
    for k, v in model.state_dict().items():
        assert torch.equal(v, ckpt["state_dict"][k]), k
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        y1 = model(x)
        y2 = load_model(out / "tiny.pt")[0](x)
    assert torch.equal(y1, y2)


def test_training_is_deterministic_per_seed(tiny_dataset: Path, tmp_path: Path) -> None:
    kw = dict(TINY, epochs=1, batch_size=16, learning_rate=0.01, val_fraction=0.25)
    a = train_model(tiny_dataset, tmp_path / "a.pt", TrainSettings(seed=3, **kw), threads=1)
    b = train_model(tiny_dataset, tmp_path / "b.pt", TrainSettings(seed=3, **kw), threads=1)
    assert a["history"][0]["train_loss"] == b["history"][0]["train_loss"]
    sa = torch.load(tmp_path / "a.pt", weights_only=True)["state_dict"]
    sb = torch.load(tmp_path / "b.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_bad_training_settings(tiny_dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="train_size: 100 is not a positive multiple of 32"):
        train_model(tiny_dataset, tmp_path / "m.pt", TrainSettings(train_size=100))
    with pytest.raises(ConfigError, match="epochs"):
        train_model(tiny_dataset, tmp_path / "m.pt", TrainSettings(epochs=0))
    assert not (tmp_path / "m.pt").exists()


def test_load_model_refuses_other_files(tmp_path: Path) -> None:
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(FormatError, match="junk.pt.*cannot be read"):
        load_model(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(
        FormatError, match=r"found \['weights'\]; expected a dict with 'state_dict'"
    ):
        load_model(tmp_path / "other.pt")


def test_scan_like_training_is_seeded_and_recorded(tiny_dataset: Path, tmp_path: Path) -> None:
    """Scan-like augmentations: two runs with one seed give one checkpoint; the settings
    are in it; a bad key is refused before any training."""
    kw = dict(**TINY, epochs=1, batch_size=4, learning_rate=0.01, val_fraction=0.25, seed=3)
    aug = {"zoom": [0.5, 1.0], "sky": 1.0, "holes": 0.5}
    a = train_model(tiny_dataset, tmp_path / "a.pt", TrainSettings(**kw, scan_augment=aug))
    b = train_model(tiny_dataset, tmp_path / "b.pt", TrainSettings(**kw, scan_augment=aug))
    assert a["history"][0]["train_loss"] == b["history"][0]["train_loss"]
    ck = torch.load(tmp_path / "a.pt", weights_only=True)
    assert ck["settings"]["scan_augment"]["zoom"] == [0.5, 1.0]
    assert ck["settings"]["scan_augment"]["sky"] == 1.0
    plain = train_model(tiny_dataset, tmp_path / "c.pt", TrainSettings(**kw))
    assert plain["history"][0]["train_loss"] != a["history"][0]["train_loss"]
    assert torch.load(tmp_path / "c.pt", weights_only=True)["settings"]["scan_augment"] is None
    with pytest.raises(ConfigError, match="scan_augment"):
        train_model(tiny_dataset, tmp_path / "d.pt", TrainSettings(**kw, scan_augment={"rain": 1}))
    assert not (tmp_path / "d.pt").exists()


def test_validation_iou_of_an_empty_union_is_nan() -> None:
    """One IoU rule (cubeseg.evaluation.iou): no stem in the truth and none predicted is NaN."""
    import math

    from cubeseg.segmentation.train import _evaluate

    class Background(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return -torch.ones_like(x[:, :1])

    images = torch.zeros((3, 3, 8, 8), dtype=torch.uint8)
    masks = torch.zeros((3, 1, 8, 8), dtype=torch.uint8)
    loss, iou = _evaluate(Background(), images, masks, [0, 2], 2, torch.device("cpu"))
    assert math.isfinite(loss) and math.isnan(iou)
    masks[2, 0, :2] = 1  # a stem the model misses: IoU 0
    assert _evaluate(Background(), images, masks, [0, 2], 2, torch.device("cpu"))[1] == 0.0


def test_bfloat16_training_is_recorded_and_gives_a_float32_checkpoint(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """``model.precision: bfloat16``: the steps run in bfloat16 (another loss than float32's
    on the same seed), the checkpoint says so and holds float32 weights that load and
    predict as any other; the default is float32; a bad value is refused before training."""
    kw = dict(**TINY, epochs=1, batch_size=8, learning_rate=0.01, val_fraction=0.25, seed=3)
    low = train_model(tiny_dataset, tmp_path / "b.pt", TrainSettings(**kw, precision="bfloat16"))
    full = train_model(tiny_dataset, tmp_path / "f.pt", TrainSettings(**kw))
    assert low["history"][0]["train_loss"] != full["history"][0]["train_loss"]
    ck = torch.load(tmp_path / "b.pt", weights_only=True)
    assert ck["settings"]["precision"] == "bfloat16"
    assert ck["settings"]["training_dtype"] == "bfloat16"
    assert all(v.dtype in (torch.float32, torch.int64) for v in ck["state_dict"].values())
    assert torch.load(tmp_path / "f.pt", weights_only=True)["settings"]["training_dtype"] == (
        "float32"
    )
    model, _ = load_model(tmp_path / "b.pt")
    with torch.no_grad():
        y = model(torch.rand(1, 3, 64, 64))
    assert y.dtype == torch.float32 and torch.isfinite(y).all()
    with pytest.raises(ConfigError, match="model.precision: got 'half'"):
        train_model(tiny_dataset, tmp_path / "h.pt", TrainSettings(**kw, precision="half"))
    assert not (tmp_path / "h.pt").exists()
