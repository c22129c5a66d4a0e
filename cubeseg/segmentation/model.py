"""The U-Net of the paper (section 2.2), built with segmentation-models-pytorch.

:func:`create_model` wraps :class:`segmentation_models_pytorch.Unet` and never
touches the network: pretrained encoder weights are taken either from a local
file the user names, or from the Hugging Face hub cache where smp 0.6 keeps
them, and only when they are already there. Anything else raises
:class:`~cubeseg.errors.WeightsUnavailableError` at once, saying how to supply
the weights.

Where smp 0.6 caches ImageNet weights
-------------------------------------
smp 0.6 downloads encoder weights with ``huggingface_hub.hf_hub_download`` from
the repository ``smp-hub/<encoder>.imagenet`` at a pinned revision (a commit
hash), file ``model.safetensors``; the file lands in the Hugging Face hub cache::

    <HF hub cache>/models--smp-hub--<encoder>.imagenet/snapshots/<revision>/model.safetensors

where ``<HF hub cache>`` is ``$HF_HUB_CACHE``, else ``$HUGGINGFACE_HUB_CACHE``,
else ``$HF_HOME/hub``, else ``$XDG_CACHE_HOME/huggingface/hub``, else
``~/.cache/huggingface/hub``. The torch hub folder (``$TORCH_HOME``) is not
used by smp 0.6 for its own encoders.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

from cubeseg.errors import ConfigError, WeightsUnavailableError

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PRECISIONS",
    "create_model",
    "hf_hub_cache_dir",
    "imagenet_weights_cache_path",
    "imagenet_weights_url",
    "native_bfloat16",
    "normalize",
    "torch_compute",
    "training_dtype",
    "valid_encoders",
]

log = logging.getLogger(__name__)

#: ImageNet channel means and standard deviations (RGB, inputs in [0, 1]).
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


@contextmanager
def torch_compute(threads: int) -> Iterator[None]:
    """PyTorch on ``threads`` CPU threads, with denormal floats flushed to zero where the
    CPU supports it (``torch.set_flush_denormal``), for the block; both restored after
    (the flush to off, PyTorch's default).

    Denormal floats are computed at a fraction of the CPU's speed. In the channels-last
    self-training steps the flush gains 1.04x in bfloat16 and nothing in float32
    (``benchmarks/bench_selftrain_step.py``, docs/segmentation.md); it changes no result
    that a float32 value above 1e-38 can express.
    """
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(threads)))
    flushed = bool(torch.set_flush_denormal(True))
    try:
        yield
    finally:
        if flushed:
            torch.set_flush_denormal(False)
        torch.set_num_threads(old)


def normalize(x: torch.Tensor) -> torch.Tensor:
    """Normalise an (N, 3, H, W) RGB batch in [0, 1] with ImageNet mean/std."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def valid_encoders() -> list[str]:
    """Names of the smp encoders :func:`create_model` accepts (``tu-<timm name>`` as well)."""
    import segmentation_models_pytorch as smp

    return list(smp.encoders.get_encoder_names())


def hf_hub_cache_dir() -> Path:
    """The Hugging Face hub cache folder, resolved from the environment *now*.

    ``huggingface_hub`` reads these variables once at import; resolving them
    here lets callers (and tests) change them at run time.
    """
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.path.expandvars(os.path.expanduser(os.environ["HF_HUB_CACHE"])))
    if os.environ.get("HUGGINGFACE_HUB_CACHE"):
        return Path(os.path.expandvars(os.path.expanduser(os.environ["HUGGINGFACE_HUB_CACHE"])))
    if os.environ.get("HF_HOME"):
        return Path(os.path.expandvars(os.path.expanduser(os.environ["HF_HOME"]))) / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "huggingface" / "hub"


def _check_encoder(encoder: str) -> None:
    names = valid_encoders()
    if encoder in names:
        return
    if encoder.startswith("tu-"):
        import timm

        if timm.is_model(encoder[3:]):
            return
        raise ConfigError(
            f"model.encoder: timm model {encoder[3:]!r} (from {encoder!r}) is unknown to timm; "
            "use 'tu-<name>' with a name from timm.list_models(), e.g. 'tu-resnet18'."
        )
    raise ConfigError(
        f"model.encoder: unknown encoder {encoder!r}; valid ones include "
        "resnet18, resnet34, resnet50, vgg16, vgg16_bn, mobilenet_v2, efficientnet-b0 "
        f"(all {len(names)}: segmentation_models_pytorch.encoders.get_encoder_names()), "
        "or 'tu-<timm model name>'."
    )


def imagenet_weights_cache_path(encoder: str) -> Path:
    """Path where smp 0.6 keeps (or would keep) the ImageNet weights of ``encoder``.

    Raises
    ------
    ConfigError
        If smp offers no ImageNet weights for this encoder.
    """
    import segmentation_models_pytorch as smp

    _check_encoder(encoder)
    if encoder.startswith("tu-"):
        raise ConfigError(
            f"model.encoder_weights: 'imagenet' is not supported offline for timm encoder "
            f"{encoder!r}; save the timm model's state dict to a file elsewhere and set "
            "model.encoder_weights to that file's path."
        )
    settings = smp.encoders.encoders[encoder]["pretrained_settings"]
    if "imagenet" not in settings:
        raise ConfigError(
            f"model.encoder_weights: encoder {encoder!r} has no 'imagenet' weights in smp; "
            f"it offers {sorted(settings)}; use null or a path to a local state dict file."
        )
    repo_id = settings["imagenet"]["repo_id"]
    revision = settings["imagenet"]["revision"]
    folder = "models--" + repo_id.replace("/", "--")
    return hf_hub_cache_dir() / folder / "snapshots" / revision / "model.safetensors"


def imagenet_weights_url(encoder: str) -> str:
    """Download address of the file :func:`imagenet_weights_cache_path` names (not fetched)."""
    import segmentation_models_pytorch as smp

    imagenet_weights_cache_path(encoder)  # validates encoder and weights
    settings = smp.encoders.encoders[encoder]["pretrained_settings"]["imagenet"]
    return (
        f"https://huggingface.co/{settings['repo_id']}/resolve/{settings['revision']}"
        "/model.safetensors"
    )


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise WeightsUnavailableError(
            f"model.encoder_weights: file {str(path)!r} does not exist; give the path of an "
            "encoder state dict (.pth/.pt/.safetensors) or null to train from scratch."
        )
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path), device="cpu")
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any reader failure means the same to the user
        raise WeightsUnavailableError(
            f"model.encoder_weights: cannot read {str(path)!r} as a state dict ({exc}); "
            "expected a torch.save'd dict of tensors or a .safetensors file."
        ) from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsUnavailableError(
            f"model.encoder_weights: {str(path)!r} does not hold a dict of tensors "
            "(an encoder state dict)."
        )
    # accept a whole-U-Net state dict too: keep its encoder part
    enc = {k[len("encoder.") :]: v for k, v in state.items() if k.startswith("encoder.")}
    if enc:
        state = enc
    return dict(state)


#: Values of ``model.precision`` and ``selftrain.precision``.
PRECISIONS = ("auto", "bfloat16", "float32")


def native_bfloat16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 natively (CUDA: ``is_bf16_supported``; CPU:
    AVX512-BF16 or AMX, as PyTorch detects them), so that autocast speeds training up
    rather than emulating it."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        fn = getattr(torch.cpu, probe, None)
        if fn is not None and bool(fn()):
            return True
    return False


def training_dtype(precision: str, device: torch.device) -> torch.dtype:
    """The autocast dtype of a ``precision`` setting (``model.precision``,
    ``selftrain.precision``) on ``device``."""
    if precision == "bfloat16" or (precision == "auto" and native_bfloat16(device)):
        return torch.bfloat16
    return torch.float32


def create_model(
    encoder: str = "resnet18",
    encoder_weights: str | os.PathLike[str] | None = None,
    decoder_channels: tuple[int, ...] | list[int] = (256, 128, 64, 32, 16),
    in_channels: int = 3,
    classes: int = 1,
) -> torch.nn.Module:
    """Build the U-Net (smp ``Unet``) with the given encoder, offline.

    Parameters
    ----------
    encoder
        segmentation-models-pytorch encoder name (``resnet18``, ``vgg16`` as in
        the paper, ...; ``tu-<timm name>`` for timm encoders).
    encoder_weights
        ``None``: random initialisation. ``"imagenet"``: smp's ImageNet weights,
        only if already in the local Hugging Face hub cache (see module notes).
        Any other string: path to a local encoder state dict (``.pth``/``.pt``
        via ``torch.load(weights_only=True)`` or ``.safetensors``); torchvision
        checkpoints such as ``resnet18-f37072fd.pth`` or ``vgg16-397923af.pth``
        work as they are (classifier keys are dropped), and so does a whole
        smp U-Net state dict (its ``encoder.*`` part is used).
    decoder_channels
        Widths of the decoder blocks, deepest first; its length is the encoder
        depth (1-5). The input side must be a multiple of ``2 ** depth``.
    in_channels, classes
        Input channels and output classes (logits, no activation).

    Returns
    -------
    torch.nn.Module
        The U-Net in training mode, on the CPU, returning logits of shape
        (N, classes, H, W).

    Raises
    ------
    ConfigError
        Unknown encoder, bad decoder_channels, or ``imagenet`` for an encoder
        without ImageNet weights.
    WeightsUnavailableError
        ImageNet weights requested but not cached, or a weights file that is
        missing, unreadable or does not fit the encoder. Raised at once; the
        network is never tried.
    """
    import segmentation_models_pytorch as smp

    _check_encoder(encoder)
    channels = [int(c) for c in decoder_channels]
    if not 1 <= len(channels) <= 5 or any(c < 1 for c in channels):
        raise ConfigError(
            f"model.decoder_channels: got {list(decoder_channels)!r}; expected 1 to 5 positive "
            "integers, deepest block first, e.g. [256, 128, 64, 32, 16]."
        )

    weights_file: Path | None = None
    if encoder_weights is not None:
        if str(encoder_weights) == "imagenet":
            weights_file = imagenet_weights_cache_path(encoder)
            if not weights_file.is_file():
                raise WeightsUnavailableError(
                    f"model.encoder_weights: ImageNet weights for encoder {encoder!r} are not in "
                    f"the local cache (looked for {str(weights_file)!r}) and cubeseg never "
                    f"downloads. Either download {imagenet_weights_url(encoder)} (or the "
                    "torchvision checkpoint of the same network) on a machine with internet "
                    "and set model.encoder_weights to the file's path, or place that file, "
                    f"named model.safetensors, at {str(weights_file)!r}; or use null to train "
                    "from scratch."
                )
        else:
            weights_file = Path(encoder_weights).expanduser()

    model = smp.Unet(
        encoder_name=encoder,
        encoder_weights=None,
        encoder_depth=len(channels),
        decoder_channels=tuple(channels),
        in_channels=3,
        classes=int(classes),
    )
    if weights_file is not None:
        state = _read_state_dict(weights_file)
        try:
            model.encoder.load_state_dict(state)
        except RuntimeError as exc:
            raise WeightsUnavailableError(
                f"model.encoder_weights: {str(weights_file)!r} does not fit encoder {encoder!r} "
                f"at depth {len(channels)}: {str(exc).splitlines()[0]}"
            ) from exc
        log.info("loaded encoder weights from %s", weights_file)
    if in_channels != 3:
        model.encoder.set_in_channels(int(in_channels), pretrained=weights_file is not None)
    return model
