"""Image features extractors of the paper's agents: a ResNet-style encoder + 2-layer MLP to a 64-d latent per image key.

The encoder of a policy is trained end to end (``"e2e"``, each of actor and critic with its own), loaded from a
pretrained checkpoint and frozen (``"frozen"``, e.g. from ``scripts/pretrain_encoder.py``) or frozen at its random
initialisation (``"random"``). A frozen encoder lets the replay buffer cache the latents of the stored images
(``sb3_simplified_q.data.latent_cache``): the extractor then receives ``(B, latent_dim)`` latents in place of the
``(B, C, H, W)`` images and passes them through.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_simplified_q.common.performance import onednn_runs

ENCODER_MODES = ("e2e", "frozen", "random")
CHECKPOINT_FORMAT = "sb3_simplified_q.image_encoder"
CHECKPOINT_VERSION = 1


class ResidualBlock(nn.Module):
    """Pre-activation residual block of two 3x3 convolutions (IMPALA's / ResNet v2's)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x + self.conv2(th.relu(self.conv1(th.relu(x))))


class ImageEncoder(nn.Module):
    """
    ResNet-style image encoder followed by a 2-layer MLP (the paper's appendix): per stage a stride-2 3x3 convolution
    and a residual block (64x64 -> 32 -> 16 -> 8 with three stages), then ``Linear -> ReLU -> Linear`` to the latent.

    :param image_shape: Channel-first image shape ``(C, H, W)``
    :param channels: Channels of each stage
    :param hidden_dim: Hidden width of the MLP
    :param latent_dim: Size of the latent
    """

    def __init__(
        self,
        image_shape: tuple[int, int, int],
        channels: tuple[int, ...] = (16, 32, 64),
        hidden_dim: int = 256,
        latent_dim: int = 64,
    ):
        super().__init__()
        if len(image_shape) != 3 or len(channels) == 0:
            raise ValueError(
                f"ImageEncoder needs a (C, H, W) image shape and at least one stage, got {image_shape}, {channels}"
            )
        self.config = {
            "image_shape": tuple(int(size) for size in image_shape),
            "channels": tuple(int(c) for c in channels),
            "hidden_dim": int(hidden_dim),
            "latent_dim": int(latent_dim),
        }
        layers: list[nn.Module] = []
        in_channels = image_shape[0]
        for out_channels in channels:
            layers += [nn.Conv2d(in_channels, out_channels, 3, stride=2, padding=1), ResidualBlock(out_channels)]
            in_channels = out_channels
        self.cnn = nn.Sequential(*layers, nn.ReLU(), nn.Flatten())
        with th.no_grad():
            n_flatten = self.cnn(th.zeros(1, *image_shape)).shape[1]
        self.mlp = nn.Sequential(nn.Linear(n_flatten, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, latent_dim))
        self.latent_dim = latent_dim
        # channels-last convolutions: oneDNN's fastest layout on CPU (measured 1.5-1.8x for the forward pass, 1.4x
        # for a bf16 training step); the parameters' values and the state dict are unchanged
        self.cnn.to(memory_format=th.channels_last)

    def forward(self, images: th.Tensor) -> th.Tensor:
        """
        :param images: Float images in [0, 1], ``(B, C, H, W)``
        :return: Latents ``(B, latent_dim)``
        """
        images = images.contiguous(memory_format=th.channels_last)
        if _fused_inference(images, self.cnn[0].weight):
            return self.mlp(self._fused_cnn(images))
        return self.mlp(self.cnn(images))

    def _fused_cnn(self, images: th.Tensor) -> th.Tensor:
        """
        ``cnn`` without gradients through oneDNN's fused convolutions: each block's ``relu(conv1(.))`` and ``x + conv2(.)``
        in the convolution's own pass, the add written into the stage's output, and the last ReLU in the last add's
        pass (the same latents up to rounding: the sums are rounded once; measured on the bf16 copy, 320 images of
        64x64, one thread: 26.7 against 35.3 ms).
        """
        layers = list(self.cnn)
        x = images
        n_stages = (len(layers) - 2) // 2
        for stage in range(n_stages):
            stem, block = layers[2 * stage], layers[2 * stage + 1]
            x = _convolution(stem, x)  # (a new tensor: the block's add may overwrite it)
            hidden = _convolution(block.conv1, th.relu(x), "relu")
            last = stage == n_stages - 1  # (the ReLU before the flatten, in the last add's pass)
            x = th.ops.mkldnn._convolution_pointwise_.binary(
                x, hidden, *_convolution_args(block.conv2), "add", None, "relu" if last else None, [], None
            )
        return x.flatten(start_dim=1)


def _convolution_args(conv: nn.Conv2d) -> tuple[Any, ...]:
    """The weight, bias and geometry of a convolution, as oneDNN's fused convolution takes them."""
    return conv.weight, conv.bias, list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups


def _convolution(conv: nn.Conv2d, x: th.Tensor, attr: str = "none") -> th.Tensor:
    """``conv(x)``, then the pointwise ``attr`` (``"relu"``) in the same pass (oneDNN)."""
    return th.ops.mkldnn._convolution_pointwise(x, *_convolution_args(conv), attr, [], "")


#: The dtypes the encoder's fused convolutions run in here (``_fused_inference``)
_FUSED_CONVOLUTION_DTYPES = tuple(
    dtype for dtype in (th.float32, th.bfloat16) if onednn_runs("_convolution_pointwise_", dtype)
)
#: Batches of at least this many images take the fused convolutions (below, their calls cost more than the passes they
#: save: measured on the bf16 copy, one thread, 1 image 1.07 against 0.91 ms, 8 images 1.59 / 1.65, 16 images 2.15 /
#: 2.37, 64 images 5.5 / 6.3 ms; float32 alike): acting, one frame at a time, keeps the modules
FUSED_CONVOLUTION_MIN_BATCH = 16


def _fused_inference(images: th.Tensor, weight: th.Tensor) -> bool:
    """
    Whether ``ImageEncoder`` takes the fused convolutions: on CPU, without gradients, outside autocast (which would
    cast the inputs of the unfused convolutions only), with images in the weights' dtype (float32, or bfloat16 where
    oneDNN runs it), in channels-last layout, in batches of at least ``FUSED_CONVOLUTION_MIN_BATCH`` images.
    """
    grad = th.is_grad_enabled() and (images.requires_grad or weight.requires_grad)
    return (
        images.device.type == "cpu"
        and not grad
        and not th.is_autocast_enabled("cpu")
        and images.dtype == weight.dtype
        and images.dtype in _FUSED_CONVOLUTION_DTYPES
        and images.dim() == 4
        and images.shape[0] >= FUSED_CONVOLUTION_MIN_BATCH
    )


def save_encoder(path: str | os.PathLike, encoder: ImageEncoder, metadata: dict[str, Any] | None = None) -> None:
    """
    Save an encoder checkpoint (architecture, weights, metadata) atomically: a temporary file, then ``os.replace``.

    :param path: Checkpoint file (conventionally ``.pt``)
    :param encoder: The encoder
    :param metadata: Extra JSON-like information (objective, steps, final loss, ...)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in encoder.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": encoder.config,
        "state_dict": state,
        "metadata": metadata or {},
    }
    tmp = path.with_name(f".{path.name}.tmp")
    th.save(payload, tmp)
    os.replace(tmp, path)


def file_sha256(path: str | os.PathLike) -> str:
    """:return: The SHA-256 of a file's bytes"""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def manifest_path(path: str | os.PathLike) -> Path:
    """:return: The manifest of an encoder checkpoint: the same name with ``.json``"""
    return Path(path).with_suffix(".json")


def write_manifest(path: str | os.PathLike, **fields: Any) -> dict[str, Any]:
    """
    Write the manifest of an encoder checkpoint (atomically): its SHA-256, its configuration and ``fields`` (the
    command that made it, the demos' seed, ...). ``load_encoder`` checks a checkpoint against its manifest.

    :param path: The checkpoint (``save_encoder``)
    :param fields: Other JSON-serialisable entries
    :return: The manifest
    """
    payload = th.load(path, map_location="cpu", weights_only=True)
    manifest = {
        "checkpoint": Path(path).name,
        "sha256": file_sha256(path),
        "config": json.loads(json.dumps(payload["config"])),
        **fields,
    }
    target = manifest_path(path)
    tmp = target.with_name(f".{target.name}.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, target)
    return manifest


def check_manifest(path: str | os.PathLike, config: dict[str, Any]) -> dict[str, Any] | None:
    """
    Check an encoder checkpoint against its manifest, where it has one.

    :param path: The checkpoint
    :param config: The configuration the checkpoint holds
    :return: The manifest, or ``None`` without one
    :raises ValueError: If the file's checksum or the configuration is not the manifest's
    """
    target = manifest_path(path)
    if not target.exists():
        return None
    try:
        manifest = json.loads(target.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{target}: not a readable encoder manifest ({error})") from error
    sha256 = file_sha256(path)
    if manifest.get("sha256") != sha256:
        raise ValueError(
            f"{os.fspath(path)}: its SHA-256 {sha256} is not the one of its manifest {target.name} "
            f"({manifest.get('sha256')}): the checkpoint was changed or is corrupt; make it again (`make encoder`)"
        )
    stored = json.loads(json.dumps(config))
    if manifest.get("config") != stored:
        raise ValueError(
            f"{os.fspath(path)}: its encoder configuration {stored} is not its manifest's {manifest.get('config')}"
        )
    return manifest


def load_encoder(path: str | os.PathLike, image_shape: tuple[int, ...] | None = None) -> ImageEncoder:
    """
    Load an encoder checkpoint written by ``save_encoder``, checked against its manifest where it has one
    (``check_manifest``; the shipped encoders all do).

    :param path: Checkpoint file, or ``"shipped:<name>"`` (``sb3_simplified_q.encoders``)
    :param image_shape: Expected channel-first image shape (checked when given)
    :return: The encoder, on the CPU
    :raises FileNotFoundError, ValueError: Naming the file and the problem
    """
    from sb3_simplified_q.encoders import resolve_encoder_checkpoint

    path = resolve_encoder_checkpoint(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"Encoder checkpoint {os.fspath(path)!r} not found")
    try:
        payload = th.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise ValueError(f"{os.fspath(path)}: not a readable encoder checkpoint ({error})") from error
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{os.fspath(path)}: not an encoder checkpoint of sb3_simplified_q (see save_encoder)")
    config = payload["config"]
    check_manifest(path, config)
    if image_shape is not None and tuple(config["image_shape"]) != tuple(image_shape):
        raise ValueError(
            f"{os.fspath(path)}: the encoder was trained on images of shape {tuple(config['image_shape'])}, "
            f"the observation space has {tuple(image_shape)}"
        )
    encoder = ImageEncoder(**config)
    encoder.load_state_dict(payload["state_dict"])
    return encoder


def channel_first_shape(space: spaces.Box) -> tuple[int, int, int]:
    """:return: The ``(C, H, W)`` shape of an image space, channel-first or channel-last"""
    shape = space.shape
    return shape if is_image_space_channels_first(space) else (shape[2], shape[0], shape[1])  # type: ignore[return-value]


class ImageDictExtractor(BaseFeaturesExtractor):
    """
    Features extractor for Dict observations with images: one ``ImageEncoder`` latent per image key, concatenated with
    the flattened vector keys (e.g. ``proprio``, ``vacuum``), in the order of the observation space.

    The extractor scales uint8 images to [0, 1] itself (``scales_images``: ``SimplifiedQPolicy`` turns SB3's
    ``normalize_images`` off for it), so that cached latents (``(B, latent_dim)`` tensors under an image key, from
    ``LatentCacheReplayBuffer``) reach it unchanged; only a frozen encoder accepts them.

    :param observation_space: Dict observation space with at least one image key
    :param encoder_mode: ``"e2e"`` (trained with the loss of its owner; the policy gives actor and critic one each),
        ``"frozen"`` (loaded from ``encoder_checkpoint``, not trained) or ``"random"`` (not trained, initialised from
        ``encoder_seed``, so that every copy and every reload is the same network)
    :param encoder_checkpoint: Checkpoint of ``save_encoder`` (one path for every image key, or image key -> path);
        required by ``"frozen"``, optional initialisation for ``"e2e"``. Its architecture replaces the arguments below.
    :param encoder_seed: Seed of the initialisation of a ``"random"`` encoder
    :param channels: Channels of the encoder's stages
    :param hidden_dim: Hidden width of the encoder's MLP
    :param latent_dim: Size of each image latent
    """

    #: Read by ``SimplifiedQPolicy``: this extractor divides images by 255 itself
    scales_images = True

    def __init__(
        self,
        observation_space: spaces.Dict,
        encoder_mode: str = "e2e",
        encoder_checkpoint: str | os.PathLike | dict[str, str | os.PathLike] | None = None,
        encoder_seed: int = 0,
        channels: tuple[int, ...] = (16, 32, 64),
        hidden_dim: int = 256,
        latent_dim: int = 64,
    ):
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"ImageDictExtractor needs a Dict observation space, got {observation_space}")
        if encoder_mode not in ENCODER_MODES:
            raise ValueError(f"Unknown encoder_mode {encoder_mode!r}, expected one of {ENCODER_MODES}")
        image_keys = [key for key, space in observation_space.spaces.items() if is_image_space(space)]
        if not image_keys:
            raise ValueError(f"ImageDictExtractor needs at least one uint8 image key, got {observation_space}")
        if encoder_mode == "frozen" and encoder_checkpoint is None:
            raise ValueError("encoder_mode='frozen' needs encoder_checkpoint (see scripts/pretrain_encoder.py)")
        if encoder_mode == "random" and encoder_checkpoint is not None:
            raise ValueError("encoder_mode='random' is a frozen random initialisation: do not pass encoder_checkpoint")
        if isinstance(encoder_checkpoint, dict):
            checkpoints = dict(encoder_checkpoint)
            missing = set(image_keys) - set(checkpoints)
            if missing:
                raise ValueError(f"encoder_checkpoint has no file for the image key(s) {sorted(missing)}")
        else:
            checkpoints = dict.fromkeys(image_keys, encoder_checkpoint) if encoder_checkpoint is not None else {}

        encoders = {}
        with th.random.fork_rng(devices=[], enabled=encoder_mode == "random"):
            if encoder_mode == "random":
                th.manual_seed(encoder_seed)
            for key in image_keys:
                shape = channel_first_shape(observation_space[key])  # type: ignore[arg-type]
                if key in checkpoints:
                    encoders[key] = load_encoder(checkpoints[key], image_shape=shape)
                else:
                    encoders[key] = ImageEncoder(shape, channels=channels, hidden_dim=hidden_dim, latent_dim=latent_dim)
        vector_dims = {
            key: int(np.prod(space.shape)) for key, space in observation_space.spaces.items() if key not in encoders
        }
        features_dim = sum(encoder.latent_dim for encoder in encoders.values()) + sum(vector_dims.values())
        super().__init__(observation_space, features_dim)
        self.encoder_mode = encoder_mode
        self.encoders = nn.ModuleDict(encoders)
        self.keys = list(observation_space.spaces)
        self.channels_first = {key: is_image_space_channels_first(observation_space[key]) for key in image_keys}  # type: ignore[arg-type]
        if self.frozen:
            self.encoders.requires_grad_(False)
            self.encoders.eval()
        #: Autocast dtype of a frozen encoder (the policy sets it from ``mixed_precision``); ``None``: float32
        self.autocast_dtype: th.dtype | None = None
        #: Image key -> (stamp of the encoder's parameters, the encoder cast to ``autocast_dtype``); not a submodule
        self._low_precision: dict[str, tuple[tuple, nn.Module]] = {}

    @property
    def frozen(self) -> bool:
        """Whether the encoders are fixed (``"frozen"`` or ``"random"``): their latents can be cached."""
        return self.encoder_mode != "e2e"

    @property
    def latent_dims(self) -> dict[str, int]:
        """Image key -> latent size."""
        return {key: encoder.latent_dim for key, encoder in self.encoders.items()}

    def train(self, mode: bool = True) -> ImageDictExtractor:
        super().train(mode)
        if self.frozen:
            self.encoders.eval()
        return self

    def low_precision_encoder(self, key: str) -> nn.Module:
        """
        The frozen encoder of ``key`` with its parameters cast to ``autocast_dtype``: autocast's arithmetic (its inputs
        are cast to that dtype too), without casting every weight at every pass. The copy is made again when the
        encoder's parameters change (``load_state_dict``, ``to``); it is not part of the state dict.

        :param key: Image key
        :return: The low-precision copy
        """
        if not self.frozen or self.autocast_dtype is None:
            raise ValueError("Only a frozen encoder under mixed precision has a low-precision copy")
        encoder = self.encoders[key]
        stamp = (self.autocast_dtype, *((p.device, p.data_ptr(), p._version) for p in encoder.parameters()))
        cached = self._low_precision.get(key)
        if cached is None or cached[0] != stamp:
            self._low_precision[key] = (stamp, copy.deepcopy(encoder).to(self.autocast_dtype))
        return self._low_precision[key][1]

    def _encode(self, key: str, images: th.Tensor) -> th.Tensor:
        images = images if self.channels_first[key] else images.permute(0, 3, 1, 2)
        with th.set_grad_enabled(th.is_grad_enabled() and not self.frozen):
            if self.autocast_dtype is None or not self.frozen:
                return self.encoders[key](images.float() / 255.0)
            return self.low_precision_encoder(key)((images.float() / 255.0).to(self.autocast_dtype)).float()

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        parts = []
        for key in self.keys:
            value = observations[key]
            if key not in self.encoders:
                parts.append(value.flatten(start_dim=1).float())
            elif value.dim() == 2:  # a cached latent
                if not self.frozen:
                    raise ValueError(f"Got cached latents for {key!r} but the encoder is trained end to end (e2e)")
                parts.append(value.float())
            else:
                parts.append(self._encode(key, value))
        return th.cat(parts, dim=1)

    @th.no_grad()
    def encode_images(self, key: str, images: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """
        Latents of uint8 images of one key, as the extractor computes them (for the latent cache).

        :param key: Image key
        :param images: ``(N, *image_shape)`` in the observation space's layout
        :param batch_size: Images per forward pass
        :return: ``(N, latent_dim)`` float32
        """
        if len(images) == 0:
            return np.zeros((0, self.encoders[key].latent_dim), dtype=np.float32)
        device = next(self.encoders[key].parameters()).device
        latents = [
            self._encode(key, th.as_tensor(images[start : start + batch_size], device=device)).float().cpu().numpy()
            for start in range(0, len(images), batch_size)
        ]
        return np.concatenate(latents).astype(np.float32, copy=False)


def image_policy_kwargs(
    encoder_mode: str = "frozen",
    encoder_checkpoint: str | os.PathLike | dict[str, str | os.PathLike] | None = None,
    actor_arch: tuple[int, ...] = (64, 64),
    critic_arch: tuple[int, ...] = (2048, 2048),
    mixed_precision: str | None = "auto",
    **extractor_kwargs: Any,
) -> dict[str, Any]:
    """
    ``policy_kwargs`` of the paper's image agents (its appendix): ``ImageDictExtractor``, actor MLP of ``tanh`` units,
    critic MLP of ``ReLU`` units; one shared encoder when it is fixed (``"frozen"``, ``"random"``), one each for actor and
    critic when it is trained (``"e2e"``).

    :param encoder_mode: ``"e2e"``, ``"frozen"`` or ``"random"`` (see ``ImageDictExtractor``)
    :param encoder_checkpoint: Pretrained encoder (``scripts/pretrain_encoder.py``), needed by ``"frozen"``
    :param actor_arch: Hidden widths of the actor's MLP
    :param critic_arch: Hidden widths of each critic's MLP
    :param mixed_precision: ``"auto"`` (the algorithm runs bf16 where the device has it natively, else float32),
        ``None`` (float32) or ``"bf16"`` (see ``SimplifiedQPolicy``)
    :param extractor_kwargs: Other keyword arguments of ``ImageDictExtractor``
    :return: The policy kwargs
    """
    if encoder_checkpoint is not None:
        extractor_kwargs["encoder_checkpoint"] = encoder_checkpoint
    return {
        "features_extractor_class": ImageDictExtractor,
        "features_extractor_kwargs": {"encoder_mode": encoder_mode, **extractor_kwargs},
        "share_features_extractor": encoder_mode != "e2e",
        "net_arch": {"pi": list(actor_arch), "qf": list(critic_arch)},
        "activation_fn": nn.Tanh,
        "critic_activation_fn": nn.ReLU,
        "mixed_precision": mixed_precision,
    }
