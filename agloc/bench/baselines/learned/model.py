"""The learned baseline's encoders and losses (PyTorch; the only modules that import torch are this
one and ``training``, and only ``agloc bench train-global`` imports them).

The image tower first predicts, from the image, the coarse view the ALS would give from its camera
(``ImageToView``: nearness and class shares on a 9 x 16 grid); the view tower is a small CNN
(``ViewEncoder``) that embeds such a view, predicted or rendered from a map item, as a unit
vector. Training on a few thousand images, a CNN that maps an image straight to an embedding
learns the train places' colours and textures instead of their geometry (tried: 0.5 % R@1 on the
benchmark city's test split, below chance); the dense target (``dense_loss``, against the view
rendered at the train image's own pose) ties the image tower to geometry pixel by pixel.
``info_nce`` is CLIP's symmetric loss, with the pairs of the batch that are not negatives (an
image within the positive radius of another pair's item) left out.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the name every PyTorch code base uses
from torch import nn

from agloc.bench.baselines.learned.inputs import N_CLASS_CODES

IMAGE_CHANNELS = 3
VIEW_CHANNELS = N_CLASS_CODES
"""Nearness (1 near .. 0 at the crop's edge, 0 for nothing) and one map per hit class (ground,
vegetation, building, other)."""


POOL = 4
"""The embedding compares views at 1/POOL of the input size (9 x 16 for 36 x 64 inputs)."""


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]


class ImageToView(nn.Module):
    """(B, 3, H, W) image -> (B, VIEW_CHANNELS, H / POOL, W / POOL) logits of the view from its camera.

    Two strided convolutions to 1/4 of the size, three more (dilated 2, 4, 1: a receptive field of
    about half the image's height, what telling a near façade from a far one takes), a 1x1 layer
    to the view's channels (nearness and the four class shares, each through a sigmoid).
    """

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        w = width
        self.net = nn.Sequential(*_conv(IMAGE_CHANNELS, w, 2), *_conv(w, 2 * w, 2), *_conv(2 * w, 2 * w, 1, 2),
                                 *_conv(2 * w, 2 * w, 1, 4), *_conv(2 * w, 2 * w, 1, 1),
                                 nn.Conv2d(2 * w, VIEW_CHANNELS, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class ViewEncoder(nn.Module):
    """(B, VIEW_CHANNELS, h, w) pooled view -> (B, dim) unit vector: three convolutions (the last two
    strided), the feature map flattened (its layout kept: a wall on the left is not a wall on the
    right), dropout, a linear layer, L2 normalisation."""

    def __init__(self, size: tuple[int, int], *, width: int = 32, dim: int = 128, dropout: float = 0.2) -> None:
        super().__init__()
        w = width
        self.net = nn.Sequential(*_conv(VIEW_CHANNELS, w, 1), *_conv(w, 2 * w, 2), *_conv(2 * w, 2 * w, 2))
        h, ww = size
        for _ in range(2):
            h, ww = (h + 1) // 2, (ww + 1) // 2
        self.drop = nn.Dropout(dropout)
        self.head = nn.Linear(2 * w * h * ww, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.head(self.drop(self.net(x).flatten(1))), dim=1)


class DualEncoder(nn.Module):
    """LIP-Loc's two towers with the image tower made of a view predictor and the view encoder.

    ``image_view(img)`` predicts the view from the image's camera (trained densely against the
    rendered one); ``embed_image`` embeds that prediction and ``embed_view`` a database view, both
    with the one ``view_encoder``, so the two towers meet in one space; CLIP's learned temperature
    scales the InfoNCE logits.
    """

    def __init__(self, size: tuple[int, int], *, width: int = 32, dim: int = 128) -> None:
        super().__init__()
        self.size = (size[0] // POOL, size[1] // POOL)
        self.image_view = ImageToView(width)
        self.view_encoder = ViewEncoder(self.size, width=width, dim=dim)
        self.log_scale = nn.Parameter(torch.tensor(float(np.log(1 / 0.07))))
        self.dim = dim

    def scale(self) -> torch.Tensor:
        """The logits' scale, 1 / temperature, capped at 100 as in CLIP."""
        return self.log_scale.exp().clamp(max=100.0)

    def predict_view(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, VIEW_CHANNELS, H / POOL, W / POOL) logits."""
        return self.image_view(images)

    def embed_image(self, images: torch.Tensor, logits: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, H, W) -> (B, dim) (``logits``: the images' ``predict_view`` when already computed)."""
        lg = self.predict_view(images) if logits is None else logits
        return self.view_encoder(torch.sigmoid(lg))

    def embed_view(self, pooled: torch.Tensor) -> torch.Tensor:
        """(B, VIEW_CHANNELS, H / POOL, W / POOL) pooled views (``pooled_views``) -> (B, dim)."""
        return self.view_encoder(pooled)


def pool_view(views: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, H / POOL, W / POOL): the share of each class and the mean nearness."""
    return F.avg_pool2d(views, POOL, ceil_mode=True)


def pooled_views(depth: np.ndarray, classes: np.ndarray, batch: int = 4096) -> np.ndarray:
    """(N, H, W) uint8 depth and class codes -> (N, VIEW_CHANNELS, H / POOL, W / POOL) float32: the
    pooled ``view_tensor``, what the view encoder and the dense loss see (made once per input)."""
    out = [pool_view(view_tensor(depth[i:i + batch], classes[i:i + batch])).numpy()
           for i in range(0, len(depth), batch)]
    h, w = -(-depth.shape[1] // POOL), -(-depth.shape[2] // POOL)
    return np.concatenate(out) if out else np.zeros((0, VIEW_CHANNELS, h, w), np.float32)


def dense_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of predicted view logits against pooled target views (soft targets in
    [0, 1], ``pooled_views``)."""
    return F.binary_cross_entropy_with_logits(logits, target)


def image_tensor(images: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32, centred (x / 255 − 0.5) / 0.25."""
    t = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    return (t / 255.0 - 0.5) / 0.25


def view_tensor(depth: np.ndarray, classes: np.ndarray) -> torch.Tensor:
    """(B, H, W) uint8 depth and class codes (``inputs.encode_depth``, ``inputs.class_code``) ->
    (B, VIEW_CHANNELS, H, W) float32: nearness, then one map per hit class."""
    d = torch.from_numpy(np.ascontiguousarray(depth)).float()
    c = torch.from_numpy(np.ascontiguousarray(classes)).long()
    near = torch.where(d > 0, 1.0 - (d - 1.0) / 254.0, torch.zeros_like(d))
    onehot = F.one_hot(c, N_CLASS_CODES).permute(0, 3, 1, 2).float()[:, 1:]
    return torch.cat([near[:, None], onehot], dim=1)


def info_nce(image_emb: torch.Tensor, view_emb: torch.Tensor, scale: torch.Tensor,
             not_negative: torch.Tensor | None = None) -> torch.Tensor:
    """Symmetric InfoNCE of (B, D) image and (B + E, D) view unit embeddings: image i and view i
    are a pair, views B.. are negatives only (they enter the image-to-view softmax).

    not_negative: (B, B + E) bool, True where image i and view j are no negatives of each other
    (the pairs themselves are ignored): those logits are left out of both softmaxes.
    """
    B = len(image_emb)
    logits = scale * image_emb @ view_emb.T
    if not_negative is not None:
        pair = torch.zeros_like(not_negative)
        pair[:, :B] = torch.eye(B, dtype=torch.bool)
        logits = logits.masked_fill(not_negative & ~pair, float("-inf"))
    target = torch.arange(B)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits[:, :B].T, target))
