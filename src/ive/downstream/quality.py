"""How close a predicted frame is to the true one: SSIM, PSNR, SSIM over the pixels that changed, and LPIPS.

Images are float tensors (N, 3, H, W) in [0, 1]. `ssim` is pytorch-msssim's (an 11-pixel Gaussian window,
sigma 1.5, over the valid region); `ssim_map` is the same computation kept per pixel, so SSIM can be averaged
over the pixels an interaction changed (`changed_mask`), which copying the frame before cannot win;
`ssim_scores` gives both from one map (the world model's test computes thousands of them). LPIPS
(Zhang et al. 2018, VGG variant, as DINO-WM reports it) needs weights this package cannot download: a
torchvision VGG16 state dict and LPIPS's linear layers; without them LPIPS is "n/a: no weights".
Imports torch; nothing here knows of runs or models.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .config import DownstreamError

NO_WEIGHTS = "n/a: no weights"


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM of each image pair (N,), pytorch-msssim's `ssim` with data_range 1."""
    from pytorch_msssim import ssim as _ssim

    return _ssim(x, y, data_range=1.0, size_average=False)


def _gaussian(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    coords = torch.arange(size, dtype=torch.float32) - size // 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    return g / g.sum()


def ssim_map(x: torch.Tensor, y: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel SSIM (N, H - size + 1, W - size + 1), averaged over channels; its mean is `ssim`."""
    c1, c2 = 0.01**2, 0.03**2
    g = _gaussian(size, sigma).to(x)
    channels = x.shape[1]
    gh = g.view(1, 1, 1, -1).repeat(channels, 1, 1, 1)
    gv = g.view(1, 1, -1, 1).repeat(channels, 1, 1, 1)

    def blur(z: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.conv2d(z, gh, groups=channels), gv, groups=channels)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x**2
    syy = blur(y * y) - mu_y**2
    sxy = blur(x * y) - mu_x * mu_y
    cs = (2 * sxy + c2) / (sxx + syy + c2)
    luminance = (2 * mu_x * mu_y + c1) / (mu_x**2 + mu_y**2 + c1)
    return (luminance * cs).mean(dim=1)


def changed_mask(before: torch.Tensor, after: torch.Tensor, threshold: float = 0.05, grow: int = 3) -> torch.Tensor:
    """Pixels (N, H, W) an interaction changed: any channel moved by more than `threshold`, grown by `grow` px."""
    changed = ((after - before).abs().amax(dim=1, keepdim=True) > threshold).float()
    if grow:
        changed = F.max_pool2d(changed, 2 * grow + 1, stride=1, padding=grow)
    return changed[:, 0] > 0


def masked_ssim(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, size: int = 11) -> torch.Tensor:
    """Mean SSIM over the masked pixels of each image (N,); NaN where the mask is empty."""
    return ssim_scores(x, y, mask, size)[1]


def ssim_scores(
    x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, size: int = 11
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole-frame SSIM (`ssim`) and SSIM over the masked pixels (`masked_ssim`) of each pair, from one SSIM map."""
    local = ssim_map(x, y, size)
    crop = size // 2
    m = mask[:, crop : mask.shape[1] - crop, crop : mask.shape[2] - crop].float()
    total = m.sum(dim=(1, 2))
    masked = torch.where(total > 0, (local * m).sum(dim=(1, 2)) / total.clamp(min=1), torch.full_like(total, torch.nan))
    return local.mean(dim=(1, 2)), masked


def psnr(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of each pair (N,), images in [0, 1]."""
    mse = ((x - y) ** 2).mean(dim=(1, 2, 3)).clamp(min=1e-10)
    return 10 * torch.log10(1 / mse)


def pixel_mse(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((x - y) ** 2).mean(dim=(1, 2, 3))


# --- LPIPS --------------------------------------------------------------------------------------------------

_VGG16 = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512)
_TAPS = (3, 8, 15, 22, 29)  # relu1_2, relu2_2, relu3_3, relu4_3, relu5_3 in torchvision's vgg16().features
_CHANNELS = (64, 128, 256, 512, 512)


class LPIPS(nn.Module):
    """LPIPS with a VGG16 backbone (torchvision's layout) and LPIPS v0.1's linear layers; lower is closer."""

    shift: torch.Tensor
    scale: torch.Tensor

    def __init__(self, vgg_weights: Path, linear_weights: Path | None = None) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels = 3
        for item in _VGG16:
            if item == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(channels, int(item), 3, padding=1), nn.ReLU(inplace=False)]
                channels = int(item)
        self.features = nn.Sequential(*layers)
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in _CHANNELS)
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))
        self._load(Path(vgg_weights), _linear_path(linear_weights))
        self.eval().requires_grad_(False)

    def _load(self, vgg: Path, linear: Path) -> None:
        state = _torch_load(vgg)
        features = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
        try:
            self.features.load_state_dict(features)
            lins = _torch_load(linear)
            self.lins.load_state_dict({f"{i}.weight": lins[f"lin{i}.model.1.weight"] for i in range(len(_CHANNELS))})
        except (RuntimeError, KeyError) as error:
            raise DownstreamError(f"LPIPS weights do not fit a VGG16 and LPIPS v0.1's linear layers: {error}") from None

    @torch.no_grad()
    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """LPIPS of each pair (N,), images in [0, 1]."""
        fx, fy = self._taps((2 * x - 1 - self.shift) / self.scale), self._taps((2 * y - 1 - self.shift) / self.scale)
        total = torch.zeros(x.shape[0], device=x.device)
        for lin, a, b in zip(self.lins, fx, fy, strict=True):
            a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
            b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
            total += lin((a - b) ** 2).mean(dim=(1, 2, 3))
        return total

    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        taps = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _TAPS:
                taps.append(x)
            if i == _TAPS[-1]:
                break
        return taps


def _linear_path(linear: Path | None) -> Path:
    if linear is not None:
        return Path(linear)
    if importlib.util.find_spec("lpips") is not None:
        path = importlib.resources.files("lpips") / "weights/v0.1/vgg.pth"
        if path.is_file():
            return Path(str(path))
    raise DownstreamError("LPIPS needs its linear layers: pass --lpips-linear vgg.pth (the lpips package's v0.1)")


def _torch_load(path: Path) -> dict[str, torch.Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError) as error:
        raise DownstreamError(f"cannot load weights from {path}: {error}") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise DownstreamError(f"{path} holds no state dict")
    return state
