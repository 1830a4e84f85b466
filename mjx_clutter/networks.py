"""Actor and twin critic of TD3 (flax.linen).

Observations are f32[B, H, W, C] images (84x84 in the paper), with the channel layout the env
contract fixes (see `OBS_LAYOUT`):

- C = 1: height above the table (m), about 0-0.1 with blocks 4 cm tall and stacks of two;
- C = 3: RGB in [0, 1];
- C = 4: RGB in [0, 1] then height (m).

`preprocess` multiplies heights by `HEIGHT_SCALE` (10 per m, so a block is 0.4 and a two-block
stack 0.8) and centres RGB at 0 (`rgb - 0.5`), so every input channel is O(1) for the first
convolution. Any other C is passed through unscaled.

Both networks use the same trunk design (`Trunk`): Nature-DQN convolutions (8x8 stride 4,
4x4 stride 2, 3x3 stride 1, ReLU, VALID padding; channels `TD3Config.trunk_channels`, a fourth
or later layer is again 3x3 stride 1), flatten, Dense(hidden) and SeLU. The actor then has
Dense(action_dim) and tanh. A critic feeds the trunk's state features and a Dense(hidden) of the
action each through BatchNorm, concatenates them, and maps them by Dense(hidden)-SeLU-Dense(1) to
a scalar Q. `TwinCritic` holds two such critics with independent parameters (and trunks and
batch statistics), submodules "q1" and "q2"; its output stacks them, f32[2, B].

BatchNorm statistics live in the `batch_stats` collection. `train=True` normalises with the
minibatch's statistics and updates the running averages (apply with `mutable=["batch_stats"]`);
`train=False` uses the running averages (targets, actor loss, acting). The actor loss uses
inference mode on purpose: in training mode a common shift of every action in the batch is
normalised away, so dQ/da would vanish along it.

Several devices: a critic built with `axis_name` (the mesh axis of `shard_map`) computes its
training-mode batch statistics over the whole global minibatch (flax BatchNorm's `axis_name`:
the per-device means of x and x^2 are averaged, one all-reduce of 2 x hidden floats a layer), so
a minibatch split over devices is normalised exactly as on one device. Parameters and batch
statistics have the same structure either way.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjx_clutter import primitives as prim

HEIGHT_SCALE = 10.0
"""Heights (m) are multiplied by this before the first convolution (1 unit = 10 cm)."""

OBS_LAYOUT = {1: "height", 3: "rgb", 4: "rgb+height"}
"""Channel layout of the policy observation per channel count (RGB in [0, 1], height in m)."""

_KERNELS = ((8, 4), (4, 2), (3, 1))  # (kernel side, stride) of conv layers 1, 2, 3 (and later)
PATCH_KERNELS = ((4, 2), (3, 2), (3, 1))  # the same for the push-frame patch (`PatchCritic`)
PATCH_CHANNELS = (8, 16, 16)
PATCH_FILL = -1.0
"""Preprocessed value of patch points off the table (a block on it reads +0.4), so that a
patch shows the table's edge."""


def preprocess(obs: jnp.ndarray) -> jnp.ndarray:
    """Scale an observation batch for the trunk.

    Args:
      obs: f32[..., H, W, C] in the `OBS_LAYOUT` of C.

    Returns:
      f32[..., H, W, C]: heights * `HEIGHT_SCALE`, RGB - 0.5; other C unchanged.
    """
    obs = obs.astype(jnp.float32)
    c = obs.shape[-1]
    if c == 1:
        return obs * HEIGHT_SCALE
    if c == 3:
        return obs - 0.5
    if c == 4:
        return jnp.concatenate([obs[..., :3] - 0.5, obs[..., 3:] * HEIGHT_SCALE], axis=-1)
    return obs


class _SquareConv(nn.Module):
    """`nn.Conv`'s fields and parameters for a VALID, square, strided convolution, shared by the
    modules that compute one otherwise, so each reads the others' checkpoints."""

    features: int
    kernel: int
    stride: int

    def kernel_and_bias(self, c: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        """("kernel" f32[k, k, c, features], "bias" f32[features]), initialised as `nn.Conv`'s."""
        k = self.kernel
        w = self.param("kernel", nn.initializers.lecun_normal(), (k, k, c, self.features))
        return w, self.param("bias", nn.initializers.zeros_init(), (self.features,))


class PatchConv(_SquareConv):
    """A VALID, square, strided convolution as one matrix product over image patches, with
    `nn.Conv`'s parameters ("kernel" f32[k, k, C, features], "bias" f32[features]), so either
    module reads the other's checkpoints: f32[..., H, W, C] -> f32[..., Ho, Wo, features].

    Why: XLA's CPU backend runs a convolution (and its gradients) inside a `lax.while_loop` or
    `lax.scan` body far slower than the same convolution alone (jax-ml/jax#12868; one TD3 update
    of 128 images: 0.22 s alone, about 6 s inside the training loop's update loop, 2-core CPU).
    Patches are strided slices and their gradients pads, which loops do not slow down."""

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        k, s, c = self.kernel, self.stride, x.shape[-1]
        w, b = self.kernel_and_bias(c)
        ho, wo = (x.shape[-3] - k) // s + 1, (x.shape[-2] - k) // s + 1
        # Patch channels in (row, column, channel) order, the kernel's own flattening order.
        cols = [
            x[..., i : i + s * (ho - 1) + 1 : s, j : j + s * (wo - 1) + 1 : s, :]
            for i in range(k)
            for j in range(k)
        ]
        return jnp.concatenate(cols, axis=-1) @ w.reshape(k * k * c, self.features) + b


class SpaceToDepthConv(_SquareConv):
    """A VALID convolution whose stride divides its kernel, run as a stride-1 convolution of
    (kernel / stride)^2 taps on the input regrouped into stride x stride blocks of pixels
    (space to depth), with `nn.Conv`'s parameters ("kernel" f32[k, k, C, features], "bias"
    f32[features]): f32[..., H, W, C] -> f32[..., Ho, Wo, features], the same function.

    Why: the first layer (8x8 stride 4 on one height channel) gives cuDNN one input channel,
    its least efficient case; regrouped it convolves 16 channels by 2x2 taps. Requires H and W
    to be multiples of the stride (84 = 4 x 21)."""

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        k, s, c = self.kernel, self.stride, x.shape[-1]
        w, b = self.kernel_and_bias(c)
        *lead, h, wd, _ = x.shape
        t = k // s
        # x[.., s i + p, s j + q, c] -> [.., i, j, (p, q, c)]; W[s a + p, s b + q, c] likewise.
        xs = x.reshape(*lead, h // s, s, wd // s, s, c)
        xs = jnp.moveaxis(xs, -4, -3).reshape(*lead, h // s, wd // s, s * s * c)
        ws = w.reshape(t, s, t, s, c, self.features).transpose(0, 2, 1, 3, 4, 5)
        ws = ws.reshape(t, t, s * s * c, self.features)
        flat = xs.reshape((-1,) + xs.shape[-3:])
        y = jax.lax.conv_general_dilated(
            flat, ws, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        return y.reshape(*lead, *y.shape[-3:]) + b


def use_patch_conv() -> bool:
    """Whether the TD3 update's networks should convolve by `PatchConv`: on the CPU backend.
    Acting and evaluation keep `nn.Conv` (XLA's convolution; cuDNN on a GPU) everywhere, so a
    policy's evaluation does not change; both give the same function up to float rounding and
    share parameters."""
    return jax.default_backend() == "cpu"


class Trunk(nn.Module):
    """Convolutional trunk + Dense(hidden) + SeLU: f32[..., H, W, C] -> f32[..., hidden].
    `patch_conv`: convolve by `PatchConv` instead of `nn.Conv` (the same parameters);
    `space_to_depth`: the first layer by `SpaceToDepthConv` where the image divides by its
    stride (the same parameters and function); `kernels`: (side, stride) of each layer, the
    last repeated; `scaled`: the input is already `preprocess`ed."""

    channels: Sequence[int] = (32, 64, 64)
    hidden: int = 256
    patch_conv: bool = False
    space_to_depth: bool = False
    kernels: Sequence[tuple[int, int]] = _KERNELS
    scaled: bool = False

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        x = obs if self.scaled else preprocess(obs)
        for i, ch in enumerate(self.channels):
            k, s = self.kernels[min(i, len(self.kernels) - 1)]
            # Named as nn.Conv names itself, so both read the same parameters.
            regroup = i == 0 and k % s == 0 and x.shape[-3] % s == 0 and x.shape[-2] % s == 0
            if self.patch_conv:
                conv = PatchConv(ch, k, s, name=f"Conv_{i}")
            elif self.space_to_depth and regroup:
                conv = SpaceToDepthConv(ch, k, s, name=f"Conv_{i}")
            else:
                conv = nn.Conv(ch, (k, k), strides=(s, s), padding="VALID", name=f"Conv_{i}")
            x = nn.relu(conv(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        return nn.selu(nn.Dense(self.hidden)(x))


class Actor(nn.Module):
    """Deterministic policy: f32[B, H, W, C] -> f32[B, action_dim] in (-1, 1), the tanh of a
    Dense layer on the trunk (`patch_conv`, `space_to_depth`: as `Trunk`'s; the same
    parameters)."""

    channels: Sequence[int] = (32, 64, 64)
    hidden: int = 256
    action_dim: int = 4
    patch_conv: bool = False
    space_to_depth: bool = False

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        x = Trunk(self.channels, self.hidden, self.patch_conv, self.space_to_depth)(obs)
        return jnp.tanh(nn.Dense(self.action_dim)(x))


def _batch_norm(train: bool, momentum: float, axis_name: str | None) -> nn.BatchNorm:
    """The critics' BatchNorm: batch statistics when `train` (over `axis_name` too), else the
    running averages."""
    return nn.BatchNorm(use_running_average=not train, momentum=momentum, axis_name=axis_name)


def _q_head(x: jnp.ndarray, hidden: int, layers: int) -> jnp.ndarray:
    """f32[..., F] -> f32[...]: `layers` Dense(hidden)-SeLU, then Dense(1). Called inside a
    critic's compact `__call__`, so its layers are the critic's own (same names as inline)."""
    for _ in range(layers):
        x = nn.selu(nn.Dense(hidden)(x))
    return nn.Dense(1)(x)[..., 0]


class Critic(nn.Module):
    """One Q network: (f32[B, H, W, C], f32[B, A]) -> f32[B], or (f32[B, H, W, C],
    f32[B, N, A]) -> f32[B, N] for N actions per observation (the trunk runs once per image).

    State features (trunk output) and action features (Dense(hidden) of the action) each pass
    BatchNorm before concatenation; `train` (static) selects batch statistics (True) or running
    averages (False); `axis_name` takes the batch statistics over that mesh axis too.
    """

    channels: Sequence[int] = (32, 64, 64)
    hidden: int = 256
    bn_momentum: float = 0.99
    train: bool = False
    head_layers: int = 2
    axis_name: str | None = None
    patch_conv: bool = False

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        train = self.train
        action = action.astype(jnp.float32)
        s = Trunk(self.channels, self.hidden, self.patch_conv)(obs)
        s = _batch_norm(train, self.bn_momentum, self.axis_name)(s)
        a = nn.Dense(self.hidden)(action)
        a = _batch_norm(train, self.bn_momentum, self.axis_name)(a)
        if a.ndim > s.ndim:  # N candidate actions per observation: one trunk pass for all N
            s = jnp.broadcast_to(s[:, None, :], a.shape[:-1] + s.shape[-1:])
        return _q_head(jnp.concatenate([s, a], axis=-1), self.hidden, self.head_layers)


def push_patch(x: jnp.ndarray, action: jnp.ndarray, size: int, zone: float) -> jnp.ndarray:
    """The map around one push, in the push's own frame.

    The map is resampled (bilinear) on a `size` x `size` grid of its own pixel spacing, turned
    so that the push heads along +column and its left is up. The start sits at row size // 2,
    column size // 4 (both on the grid, so the start's own pixel is read): a quarter of the
    patch lies behind the start and three quarters ahead (84 pixels over the 0.4 m table, size
    40: 4.8 cm behind, 14.3 cm ahead, 9.5 cm to each side). Points off the map read
    `PATCH_FILL`. A push at 0 degrees from a pixel centre gives a plain crop of the map.

    Args:
      x: f32[H, W, C], H == W, the `preprocess`ed map (square pixels over the whole table).
      action: f32[4] in [-1, 1] (`primitives.action_to_push`).
      size: the patch side (pixels).
      zone: the push zone's side as a fraction of the table's (`EnvConfig.push_zone`).

    Returns:
      f32[size, size, C].
    """
    h, w, c = x.shape
    if h != w:
        raise ValueError(f"push_patch: needs a square map of square pixels, got {h} x {w}")
    a = jnp.clip(action.astype(jnp.float32), -1.0, 1.0)
    # Pixel (i, j) has its centre at table x = (j + 0.5) / W - 0.5, y = 0.5 - (i + 0.5) / H
    # (in table sides); a start (a1, a2) lies at a * zone / 2 of them.
    j0 = (a[0] * zone / 2 + 0.5) * w - 0.5
    i0 = (0.5 - a[1] * zone / 2) * h - 0.5
    theta = prim.action_direction(a)
    u = jnp.arange(size, dtype=jnp.float32) - size // 4  # along the push
    v = size // 2 - jnp.arange(size, dtype=jnp.float32)  # to its left
    uu, vv = jnp.meshgrid(u, v)  # [rows (v), columns (u)]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    jj = j0 + uu * cos - vv * sin
    ii = i0 - (uu * sin + vv * cos)  # table +y is image up
    sample = lambda ch: jax.scipy.ndimage.map_coordinates(  # noqa: E731
        ch, [ii, jj], order=1, mode="constant", cval=PATCH_FILL
    )
    return jnp.stack([sample(x[..., k]) for k in range(c)], axis=-1)


class PatchCritic(nn.Module):
    """One Q network that reads only the map around the push, in the push's frame
    (`push_patch`): (f32[B, H, W, C], f32[B, A]) -> f32[B], or with f32[B, N, A] -> f32[B, N].

    The patch fixes where and which way the push goes, so the action enters only through it:
    the same blocks at the same place relative to a push get the same value anywhere on the
    table and in any direction, which the paper's critic (the whole image, the action as four
    numbers) has to learn separately for each place and direction. The patch's trunk
    (`PATCH_KERNELS`, `PATCH_CHANNELS`), BatchNorm of its features (as `Critic`'s state
    features), then `head_layers` Dense(hidden)-SeLU and Dense(1).
    """

    size: int = 40
    zone: float = 0.6
    channels: Sequence[int] = PATCH_CHANNELS
    hidden: int = 256
    bn_momentum: float = 0.99
    train: bool = False
    head_layers: int = 2
    axis_name: str | None = None
    patch_conv: bool = False

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        x = preprocess(obs)
        one = lambda o, a: push_patch(o, a, self.size, self.zone)  # noqa: E731
        if action.ndim == x.ndim - 1:  # N actions per observation
            one = jax.vmap(one, in_axes=(None, 0))
        p = jax.vmap(one)(x, action)
        s = Trunk(self.channels, self.hidden, self.patch_conv, kernels=PATCH_KERNELS, scaled=True)(
            p
        )
        s = _batch_norm(self.train, self.bn_momentum, self.axis_name)(s)
        return _q_head(s, self.hidden, self.head_layers)


class TwinCritic(nn.Module):
    """Two independent critics "q1", "q2": (f32[B, H, W, C], f32[B, A]) -> f32[2, B] (Q1, Q2);
    with actions f32[B, N, A], f32[2, B, N]. `patch` > 0: each is a `PatchCritic` on a patch of
    that side (`patch_zone`: the push zone's fraction of the table), else the paper's
    `Critic`.

    Two explicit submodules rather than `nn.vmap`: a vmapped convolution becomes a grouped
    convolution, which XLA on CPU ran 4.5x slower (46 vs 10 ms for a gradient, batch 64).
    """

    channels: Sequence[int] = (32, 64, 64)
    hidden: int = 256
    bn_momentum: float = 0.99
    axis_name: str | None = None
    patch_conv: bool = False
    patch: int = 0
    patch_zone: float = 0.6

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray, train: bool = False) -> jnp.ndarray:
        if self.patch > 0:
            return jnp.stack([
                PatchCritic(
                    self.patch, self.patch_zone, hidden=self.hidden, bn_momentum=self.bn_momentum,
                    train=train, axis_name=self.axis_name, patch_conv=self.patch_conv,
                    name=f"q{i + 1}",
                )(obs, action)
                for i in range(2)
            ])  # fmt: skip
        qs = [
            Critic(
                self.channels, self.hidden, self.bn_momentum, train,
                axis_name=self.axis_name, patch_conv=self.patch_conv, name=f"q{i + 1}",
            )(obs, action)
            for i in range(2)
        ]  # fmt: skip
        return jnp.stack(qs)


def use_space_to_depth() -> bool:
    """Whether the actor's first layer runs as `SpaceToDepthConv`: on a GPU, where it took the
    actor from 1.197 to 0.966 ms for 4096 images (H100, docs/PERFORMANCE.md). Elsewhere XLA's
    convolution stays; the parameters and the function are the same either way."""
    return jax.default_backend() == "gpu"


def make_networks(
    cfg,
    action_dim: int = 4,
    axis_name: str | None = None,
    patch_conv: bool = False,
    space_to_depth: bool | None = None,
) -> tuple[Actor, TwinCritic]:
    """The actor and twin critic that a `TD3Config` describes (`axis_name`: the critics'
    BatchNorm statistics span that mesh axis, see the module docstring; `patch_conv`: their
    trunks convolve by `PatchConv`, the same parameters; `space_to_depth`: the actor's first
    layer by `SpaceToDepthConv`, `use_space_to_depth()` when None; `patch_conv` wins)."""
    if space_to_depth is None:
        space_to_depth = use_space_to_depth()
    channels = tuple(cfg.trunk_channels)
    if cfg.critic_patch and action_dim != 4:
        raise ValueError(f"critic_patch needs the 4-number push action, not {action_dim}")
    actor = Actor(channels, cfg.hidden, action_dim, patch_conv, space_to_depth)
    critic = TwinCritic(
        channels, cfg.hidden, cfg.bn_momentum, axis_name, patch_conv,
        patch=cfg.critic_patch, patch_zone=cfg.critic_patch_zone,
    )  # fmt: skip
    return actor, critic
