"""SVA: the Steerable Video Action model, with UVA as its trace-free special case.

One model, three ways to feed the steering trace (``SVAConfig.trace_mode``):

* ``"channel"`` (SVA): the trace latent of spatial position i is concatenated
  on the channel axis with the history latent of position i, in every frame
  slot, before the history projection ("spatial alignment").
* ``"sequence"`` (ablation "no spatial alignment"): the N trace tokens get
  their own projection and are appended after the N video tokens of every
  frame slot, so each slot holds 2N tokens.
* ``"none"`` (UVA): no trace.

Token layout (UVA): history frame k and future frame k share one frame slot;
token i of the slot is token_proj([future_proj(future latent i, or a learned
mask latent), history_proj(history latent i [+ trace latent i]), action
embedding]) + temporal_pos[k] + spatial_pos[i]. Action j of the chunk is
embedded on the j-th 1/chunk of the flattened (slot, token) sequence and a
learned "no action" embedding replaces it whenever actions are not an input.
With language, a projected text vector (or a learned null vector, dropped
with p = lang_drop_prob for classifier-free guidance) fills n_lang_tokens
prefix tokens. With ``proprio_dim`` > 0 the robot's own state at the current
frame (normalized, ``--data.proprio``) is projected and added to every video
token, in every mode: a global condition of the whole sequence.

Batch contract (latents only: the VAE is frozen and runs outside the model,
see :func:`encode_window_images`):

==============  ===========================  ==========================================
key             shape                        meaning
==============  ===========================  ==========================================
history         (B, h', n, n, C) float       scaled VAE latents of the h' past frames
future          (B, h, n, n, C) float        scaled VAE latents of the h future frames
trace           (B, n, n, C) float           scaled VAE latent of the trace image
                                             (ignored, may be absent, for "none")
actions         (B, chunk, action_dim)       normalized to [-1, 1]; any finite value
                                             where has_actions is False
has_actions     (B,) bool                    False for actionless windows (optional,
                                             default all True)
lang            (B, text_dim) float          text vector (required iff use_lang)
proprio         (B, proprio_dim) float       the robot's state at the current frame (iff
                                             proprio_dim > 0)
==============  ===========================  ==========================================

h' must equal h (frame slots pair them). Other keys (the loader's
history_mask / future_mask / action_mask, language_id, ...) are ignored:
frames and actions padded past an episode's end are trained on, as in UVA
and DP. In ``"sequence"`` mode the decoder outputs at trace positions are
discarded; both heads read the video positions only. Training modes (``mode`` is a
traced int32, scalar or (B,), so one compiled step serves all of them):

======  =========  =======================================  ==============
mode    name       inputs                                   loss
======  =========  =======================================  ==============
0       video      history, masked future                   video
1       dynamics   history, masked future, actions          video
2       policy     history, future fully masked             action
3       inverse    future visible, history masked           action
4       full       history, masked future                   video + action
======  =========  =======================================  ==============

A window with has_actions = False is always trained in mode 0: video loss
only, and its actions never reach the network (zero gradient to them).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sva_jax.models import Derived, diffusion
from sva_jax.models.init import init_unoptimized
from sva_jax.models import vae as vae_lib
from sva_jax.models.diffusion import DiffusionConfig
from sva_jax.models.heads import ActionFeatures, ActionHeadConfig, HeadConfig, MLPAdaLNHead
from sva_jax.models.text import LangProjection
from sva_jax.models.transformer import EncoderDecoder, TransformerConfig, dense_init, pos_init

Array = Any

TRACE_MODES = ("channel", "sequence", "none")
MODES = ("video", "dynamics", "policy", "inverse", "full")
MODE_VIDEO, MODE_DYNAMICS, MODE_POLICY, MODE_INVERSE, MODE_FULL = range(len(MODES))
VIDEO_LOSS_MODES = (MODE_VIDEO, MODE_DYNAMICS, MODE_FULL)  # the modes that train the video head


@dataclasses.dataclass(frozen=True)
class SVAConfig:
    """SVA / UVA model. Defaults: the ``gpu`` preset (128x128 frames, VAE /16 -> 8x8 latents)."""

    # Fields marked Derived are filled in by the training config's model family (sva_jax.models.families)
    # from --trace-mode, --data.*, --vae.*, --text.dim and --bf16, so they are not command-line flags.
    trace_mode: Derived[str] = "channel"  # "channel" (SVA), "sequence" (no spatial alignment), "none" (UVA)
    latent_size: Derived[int] = 8  # n: latent grid n x n per frame (image 128 / VAE downsampling 16)
    latent_channels: Derived[int] = 16  # C: VAE latent channels
    n_history: Derived[int] = 4  # h': past frames (must equal n_future)
    n_future: Derived[int] = 4  # h: predicted frames
    action_chunk: Derived[int] = 16  # actions predicted per step
    action_dim: Derived[int] = 7  # 3 delta position + 3 delta axis-angle + gripper, normalized
    use_lang: bool = False  # language prefix tokens (--model uva always has them)
    text_dim: Derived[int] = 512  # size of the text vectors in batch["lang"]
    proprio_dim: Derived[int] = 0  # width of batch["proprio"] (--data.proprio); 0: no proprio input
    n_lang_tokens: int = 64  # prefix tokens the text vector is repeated into (UVA: 64)
    lang_drop_prob: float = 0.1  # training: replace the text by a learned null vector (for guidance)
    cfg_scale: float = 1.0  # classifier-free guidance on language at inference; 1 = off
    transformer: TransformerConfig = TransformerConfig()
    video_head: HeadConfig = HeadConfig()  # per-token epsilon head for video latents
    action_head: ActionHeadConfig = ActionHeadConfig()
    diffusion: DiffusionConfig = DiffusionConfig()  # video latents: cosine, 1000 steps, 100 at inference
    action_diffusion: DiffusionConfig = DiffusionConfig(clip_sample=True)  # actions live in [-1, 1]
    diffusion_batch_mul: int = 4  # noise draws per token / action per step (MAR: 4)
    mask_ratio_min: float = 0.7  # mask ratio ~ normal(loc, scale) truncated to [min, max]
    mask_ratio_max: float = 1.0
    mask_ratio_loc: float = 1.0
    mask_ratio_scale: float = 0.25
    action_loss_weight: float = 1.0  # loss = video + weight * action (UVA: 1:1)
    # finetune: P(mode) of each window, in MODES order. Policy (the mode the evaluator acts in) drawn 4x as often
    # as each other mode: 12 % lower held-out action MSE than uniform, paired over 56 windows (BUILD_NOTES.md).
    mode_weights: tuple[float, ...] = (1.0, 1.0, 4.0, 1.0, 1.0)
    num_video_iters: int = 8  # MaskGIT iterations of predict_video_and_actions (<= n*n)
    video_temperature: float = 0.95  # scales the per-step noise of video sampling
    action_temperature: float = 1.0
    compute_dtype: Derived[str] = "float32"  # "bfloat16": mixed precision (float32 parameters, bf16 matmuls)

    def __post_init__(self):
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"SVAConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.trace_mode not in TRACE_MODES:
            raise ValueError(f"SVAConfig.trace_mode must be one of {TRACE_MODES}, got {self.trace_mode!r}")
        if self.n_history != self.n_future:
            raise ValueError(
                f"SVAConfig.n_history={self.n_history} must equal n_future={self.n_future}: "
                "history frame k and future frame k share one frame slot"
            )
        if self.latent_size % self.action_head.pool_size:
            raise ValueError(
                f"SVAConfig.action_head.pool_size={self.action_head.pool_size} "
                f"must divide latent_size={self.latent_size}"
            )
        if not 1 <= self.num_video_iters <= self.n_tokens:
            raise ValueError(f"SVAConfig.num_video_iters must be in [1, {self.n_tokens}], got {self.num_video_iters}")
        if self.cfg_scale != 1.0 and not self.use_lang:
            raise ValueError("SVAConfig.cfg_scale != 1 needs use_lang=True (guidance is on language)")
        if not 0.0 < self.mask_ratio_min <= self.mask_ratio_max <= 1.0:
            raise ValueError("SVAConfig needs 0 < mask_ratio_min <= mask_ratio_max <= 1")
        w = self.mode_weights
        if len(w) != len(MODES) or min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"SVAConfig.mode_weights needs {len(MODES)} weights >= 0 (for {MODES}) "
                             f"with a positive sum, got {tuple(w)}")

    @property
    def n_tokens(self) -> int:
        """N: video tokens per frame."""
        return self.latent_size**2

    @property
    def tokens_per_slot(self) -> int:
        return self.n_tokens * (2 if self.trace_mode == "sequence" else 1)

    @property
    def prefix_len(self) -> int:
        return self.n_lang_tokens if self.use_lang else 0

    @property
    def seq_len(self) -> int:
        return self.prefix_len + self.n_future * self.tokens_per_slot

    @classmethod
    def tiny(cls, **overrides) -> "SVAConfig":
        """Seconds-to-compile model for tests: 4x4x4 latents, 2+2 frames, chunk of 8 actions."""
        base = cls(
            latent_size=4,
            latent_channels=4,
            n_history=2,
            n_future=2,
            action_chunk=8,
            action_dim=3,
            text_dim=16,
            n_lang_tokens=2,
            transformer=TransformerConfig.tiny(),
            video_head=HeadConfig.tiny(),
            action_head=ActionHeadConfig.tiny(),
            diffusion=DiffusionConfig.tiny(),
            action_diffusion=DiffusionConfig.tiny(clip_sample=True),
            diffusion_batch_mul=2,
            num_video_iters=2,
        )
        return dataclasses.replace(base, **overrides)

    def fake_batch(self, key: Array, batch: int) -> dict[str, Array]:
        """A batch of the contract's shapes: unit-Gaussian latents, uniform actions, all with actions."""
        ks = jax.random.split(key, 5)
        lat = (self.latent_size, self.latent_size, self.latent_channels)
        out = {
            "history": jax.random.normal(ks[0], (batch, self.n_history) + lat),
            "future": jax.random.normal(ks[1], (batch, self.n_future) + lat),
            "trace": jax.random.normal(ks[2], (batch,) + lat),
            "actions": jax.random.uniform(ks[3], (batch, self.action_chunk, self.action_dim), minval=-1, maxval=1),
            "has_actions": jnp.ones((batch,), bool),
        }
        if self.use_lang:
            lang = jax.random.normal(ks[4], (batch, self.text_dim))
            out["lang"] = lang / jnp.linalg.norm(lang, axis=-1, keepdims=True)
        if self.proprio_dim:
            out["proprio"] = jax.random.uniform(jax.random.fold_in(key, 5), (batch, self.proprio_dim), minval=-1,
                                                maxval=1)
        return out


class SVANet(nn.Module):
    """Parameters and pieces of the model; :class:`SVA` composes them into loss and samplers."""

    cfg: SVAConfig

    def setup(self):
        c = self.cfg
        w, ch = c.transformer.width, c.latent_channels
        self.future_proj = nn.Dense(w, kernel_init=dense_init)
        self.history_proj = nn.Dense(w, kernel_init=dense_init)
        self.action_proj = nn.Dense(w, kernel_init=dense_init)
        self.token_proj = nn.Dense(w, kernel_init=dense_init)
        if c.trace_mode == "sequence":
            self.trace_proj = nn.Dense(w, kernel_init=dense_init)
        self.future_mask_latent = self.param("future_mask_latent", pos_init, (ch,))
        self.history_mask_latent = self.param("history_mask_latent", pos_init, (ch,))
        self.no_action_embed = self.param("no_action_embed", pos_init, (w,))
        self.temporal_pos = self.param("temporal_pos", pos_init, (c.n_future, w))
        self.spatial_pos = self.param("spatial_pos", pos_init, (c.tokens_per_slot, w))
        if c.proprio_dim:
            self.proprio_proj = nn.Dense(w, kernel_init=dense_init)
        if c.use_lang:
            self.lang_proj = LangProjection(w)
            self.lang_null = self.param("lang_null", pos_init, (c.text_dim,))
            self.lang_pos = self.param("lang_pos", pos_init, (c.n_lang_tokens, w))
        dt = jnp.dtype(c.compute_dtype)
        self.backbone = EncoderDecoder(c.transformer, dt)
        self.video_head = MLPAdaLNHead(c.video_head, ch, dt)
        self.action_features = ActionFeatures(c.action_head, c.action_chunk)
        self.action_head = MLPAdaLNHead(c.action_head.head, c.action_dim, dt)

    def tokens_to_z(
        self,
        history: Array,  # (B, T, n, n, C)
        future: Array,  # (B, T, n, n, C)
        trace: Array | None,  # (B, n, n, C)
        actions: Array,  # (B, chunk, action_dim)
        lang: Array | None,  # (B, text_dim)
        future_mask: Array,  # (B, N) bool, True = future token hidden (same for all frames)
        history_masked: Array,  # (B,) bool
        actions_visible: Array,  # (B,) bool
        lang_visible: Array,  # (B,) bool
        train: bool,
        proprio: Array | None = None,  # (B, proprio_dim), iff cfg.proprio_dim
    ) -> Array:
        """Inputs -> decoder outputs of the video tokens (B, T, N, width)."""
        c = self.cfg
        b, t, n_tok, ch, w = history.shape[0], c.n_future, c.n_tokens, c.latent_channels, c.transformer.width
        hist = history.reshape(b, t, n_tok, ch)
        fut = jnp.where(future_mask[:, None, :, None], self.future_mask_latent, future.reshape(b, t, n_tok, ch))
        hist = jnp.where(history_masked[:, None, None, None], self.history_mask_latent, hist)
        if c.trace_mode == "channel":
            tr = jnp.broadcast_to(trace.reshape(b, 1, n_tok, ch), (b, t, n_tok, ch))
            hist = jnp.concatenate([hist, tr], axis=-1)
        act = _spread_actions(self.action_proj(actions), t * n_tok).reshape(b, t, n_tok, w)
        act = jnp.where(actions_visible[:, None, None, None], act, self.no_action_embed)
        tok = self.token_proj(jnp.concatenate([self.future_proj(fut), self.history_proj(hist), act], axis=-1))
        if c.trace_mode == "sequence":
            tr_tok = jnp.broadcast_to(self.trace_proj(trace.reshape(b, 1, n_tok, ch)), (b, t, n_tok, w))
            tok = jnp.concatenate([tok, tr_tok], axis=2)
        tok = tok + self.temporal_pos[None, :, None] + self.spatial_pos[None, None]
        if c.proprio_dim:
            tok = tok + self.proprio_proj(proprio)[:, None, None]
        x = tok.reshape(b, t * c.tokens_per_slot, w)
        if c.use_lang:
            text = jnp.where(lang_visible[:, None], lang, self.lang_null)
            prefix = self.lang_proj(text)[:, None] + self.lang_pos[None]
            x = jnp.concatenate([prefix, x], axis=1)
        z = self.backbone(x, train)[:, c.prefix_len :]
        return z.reshape(b, t, c.tokens_per_slot, w)[:, :, :n_tok]

    def video_eps(self, x_t: Array, t: Array, z: Array) -> Array:
        """Per-token epsilon: x_t (M, C), t (M,), z (M, width)."""
        return self.video_head(x_t, t, z)

    def action_cond(self, z: Array) -> Array:
        """Decoder outputs (B, T, N, width) -> per-action condition (B, chunk, F)."""
        b, t, _, w = z.shape
        n = self.cfg.latent_size
        return self.action_features(z.reshape(b, t, n, n, w))

    def action_eps(self, a_t: Array, t: Array, cond: Array) -> Array:
        """Per-action epsilon: a_t (M, action_dim), t (M,), cond (M, F)."""
        return self.action_head(a_t, t, cond)

    def __call__(self, batch: dict[str, Array]) -> tuple[Array, Array]:
        """Touches every parameter once (used by init)."""
        c = self.cfg
        b = batch["history"].shape[0]
        masks = (jnp.ones((b, c.n_tokens), bool), jnp.zeros((b,), bool), jnp.ones((b,), bool), jnp.ones((b,), bool))
        z = self.tokens_to_z(
            batch["history"], batch["future"], batch.get("trace"), batch["actions"], batch.get("lang"), *masks, False,
            batch.get("proprio"),
        )
        zt = z.reshape(-1, z.shape[-1])
        t = jnp.zeros((zt.shape[0],), jnp.int32)
        eps_v = self.video_eps(batch["future"].reshape(-1, c.latent_channels), t, zt)
        cond = self.action_cond(z).reshape(-1, c.action_head.feature_dim)
        t_a = jnp.zeros((cond.shape[0],), jnp.int32)
        eps_a = self.action_eps(batch["actions"].reshape(-1, c.action_dim), t_a, cond)
        return eps_v, eps_a


def _spread_actions(embedded: Array, flat: int) -> Array:
    """(B, chunk, W) action embeddings -> (B, flat, W): action j on the j-th 1/chunk of the token sequence.

    A repeat when chunk divides ``flat`` (every preset), else a constant one-hot matmul. Either way no
    gather with constant indices: its gradient, a scatter-add, was constant-folded by XLA for ~23 s of
    the ``gpu`` train step's compile.
    """
    chunk = embedded.shape[1]
    if flat % chunk == 0:
        return jnp.repeat(embedded, flat // chunk, axis=1)
    owner = (np.arange(flat) * chunk) // flat
    one_hot = (owner[:, None] == np.arange(chunk)[None, :]).astype(np.float32)
    return jnp.einsum("fa,baw->bfw", one_hot.astype(embedded.dtype), embedded)


def _weighted_mean(values: Array, weights: Array) -> Array:
    """sum(w * v) / max(sum(w), 1): exactly 0 when every weight is 0."""
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1.0)


def _guided(eps_fn, scale: float):
    """eps(x, t, cond) -> eps with classifier-free guidance over cond = (cond_text, cond_null)."""
    if scale == 1.0:
        return eps_fn

    def fn(x, t, cond):
        e_c, e_u = eps_fn(x, t, cond[0]), eps_fn(x, t, cond[1])
        return e_u + scale * (e_c - e_u)

    return fn


class SVA:
    """Pure functions of (params, arrays) for training and inference; jit them at the call site.

    ``jax.jit(model.loss)``, ``jax.jit(model.predict_actions)`` and
    ``jax.jit(model.predict_video_and_actions)`` each compile once per shape;
    a whole prediction (transformer passes + all diffusion steps) is one call.
    """

    def __init__(self, cfg: SVAConfig):
        self.cfg = cfg
        self.net = SVANet(cfg)

    def init(self, key: Array) -> Any:
        """Fresh parameters (see :func:`sva_jax.models.init.init_unoptimized`)."""

        def fn(key):
            k_params, k_batch = jax.random.split(key)
            return self.net.init(k_params, self.cfg.fake_batch(k_batch, 1))

        return init_unoptimized(fn, key)

    # ------------------------------------------------------------------ checks
    def _check(self, name: str, x: Array | None, shape: tuple[int | None, ...]) -> None:
        if x is None:
            c = self.cfg
            why = f"trace_mode={c.trace_mode!r}, use_lang={c.use_lang}, proprio_dim={c.proprio_dim}"
            raise ValueError(f"SVA: batch field {name!r} is required ({why})")
        if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
            want = tuple("B" if s is None else s for s in shape)
            raise ValueError(f"SVA: batch field {name!r} has shape {tuple(x.shape)}, expected {want}")

    def _check_obs(self, history: Array, trace: Array | None, lang: Array | None, proprio: Array | None = None) -> None:
        c = self.cfg
        lat = (c.latent_size, c.latent_size, c.latent_channels)
        self._check("history", history, (None, c.n_history) + lat)
        if c.trace_mode != "none":
            self._check("trace", trace, (None,) + lat)
        if c.use_lang:
            self._check("lang", lang, (None, c.text_dim))
        if c.proprio_dim:
            self._check("proprio", proprio, (None, c.proprio_dim))

    # ---------------------------------------------------------------- training
    def mask_ratio(self, key: Array) -> Array:
        """One mask ratio for the batch: normal(loc, scale) truncated to [min, max]."""
        c = self.cfg
        lo = (c.mask_ratio_min - c.mask_ratio_loc) / c.mask_ratio_scale
        hi = (c.mask_ratio_max - c.mask_ratio_loc) / c.mask_ratio_scale
        return c.mask_ratio_loc + c.mask_ratio_scale * jax.random.truncated_normal(key, lo, hi)

    def video_windows(self, batch: int) -> int:
        """How many leading windows of a :meth:`sample_modes` batch can be in a mode with video loss."""
        w = np.asarray(self.cfg.mode_weights, np.float64)
        return int(math.ceil(batch * w[list(VIDEO_LOSS_MODES)].sum() / w.sum() - 1e-9))

    def sample_modes(self, key: Array, batch: int) -> Array:
        """(batch,) int32 training modes with ``cfg.mode_weights``, stratified by whether they train video.

        The first :meth:`video_windows` windows draw from the modes with video loss (video, dynamics, full),
        the rest from those without (policy, inverse), each by its weight; the one window on the boundary,
        where ``batch * P(video loss)`` is fractional, joins the first group with that fraction's
        probability. The loader's windows come in random order, so every window's mode has the configured
        distribution, and the loss knows which windows can carry video loss without looking
        (:meth:`loss`'s ``video_windows``).
        """
        w = np.asarray(self.cfg.mode_weights, np.float64)
        has_video = np.isin(np.arange(len(MODES)), VIDEO_LOSS_MODES)
        k = self.video_windows(batch)
        boundary = batch * w[has_video].sum() / w.sum() - (k - 1)  # P(window k - 1 trains video)
        k_in, k_out, k_edge = jax.random.split(key, 3)

        def draw(key, group):
            g = np.where(group, w, 0.0)
            if g.sum() == 0:  # a group nothing is drawn from (k is 0 or batch)
                return jnp.zeros((batch,), jnp.int32)
            return jax.random.choice(key, len(MODES), (batch,), p=jnp.asarray(g / g.sum())).astype(jnp.int32)

        row = jnp.arange(batch)
        first = (row < k - 1) | ((row == k - 1) & jax.random.bernoulli(k_edge, boundary))
        return jnp.where(first, draw(k_in, has_video), draw(k_out, ~has_video))

    def random_future_mask(self, key: Array, batch: int) -> Array:
        """(B, N) bool: ceil(ratio * N) spatial tokens hidden, a random token order per sample."""
        k_ratio, k_order = jax.random.split(key)
        n = self.cfg.n_tokens
        num_masked = jnp.ceil(self.mask_ratio(k_ratio) * n).astype(jnp.int32)
        rank = jnp.argsort(jnp.argsort(jax.random.uniform(k_order, (batch, n)), axis=-1), axis=-1)
        return rank < num_masked

    def loss(self, params: Any, batch: dict[str, Array], key: Array, mode: Array,
             video_windows: int | None = None) -> tuple[Array, dict[str, Array]]:
        """Training loss of one batch in ``mode`` (see module docstring) and its parts.

        ``video_windows``: the video head runs on the first this many windows only (None: all of them).
        The caller promises that the others carry no video loss: modes from :meth:`sample_modes` (its
        first :meth:`video_windows` are the only ones that can be in a video mode) and actions in every
        window (one without is trained in video mode). The loss is then the same, its noise and timesteps
        drawn as for the whole batch, and the head's cost, most of a finetune step's FLOPs, falls by the
        share of windows in policy and inverse mode.
        """
        c = self.cfg
        history, future = batch["history"], batch["future"]
        trace, lang, proprio = batch.get("trace"), batch.get("lang"), batch.get("proprio")
        self._check_obs(history, trace, lang, proprio)
        b = history.shape[0]
        self._check("future", future, (b, c.n_future, c.latent_size, c.latent_size, c.latent_channels))
        self._check("actions", batch["actions"], (b, c.action_chunk, c.action_dim))
        has_actions = jnp.asarray(batch.get("has_actions", jnp.ones((b,), bool)), bool)
        self._check("has_actions", has_actions, (b,))

        mode = jnp.broadcast_to(jnp.asarray(mode, jnp.int32), (b,))
        mode = jnp.where(has_actions, mode, MODE_VIDEO)
        actions = jnp.where(has_actions[:, None, None], batch["actions"], 0.0)
        k_mask, k_lang, k_drop, k_video, k_action = jax.random.split(key, 5)

        future_mask = jnp.where(
            (mode == MODE_POLICY)[:, None],
            True,
            jnp.where((mode == MODE_INVERSE)[:, None], False, self.random_future_mask(k_mask, b)),
        )
        lang_visible = jax.random.bernoulli(k_lang, 1.0 - c.lang_drop_prob, (b,))
        z = self.net.apply(
            params,
            history,
            future,
            trace,
            actions,
            lang,
            future_mask,
            mode == MODE_INVERSE,
            mode == MODE_DYNAMICS,
            lang_visible,
            True,
            proprio,
            method=SVANet.tokens_to_z,
            rngs={"dropout": k_drop},
        )

        mul = c.diffusion_batch_mul
        nv = b if video_windows is None else video_windows
        video_mode = jnp.isin(mode, jnp.asarray(VIDEO_LOSS_MODES))
        video_w = (video_mode[:, None, None] & future_mask[:, None, :]).astype(jnp.float32)
        video_w = jnp.broadcast_to(video_w, (b, c.n_future, c.n_tokens))[:nv].reshape(-1)
        rows = nv * c.n_future * c.n_tokens * mul  # the head's inputs of the first nv windows
        x0 = jnp.repeat(future[:nv].reshape(-1, c.latent_channels), mul, axis=0)
        zt = jnp.repeat(z[:nv].reshape(-1, z.shape[-1]), mul, axis=0)
        t, noise = diffusion.draw_noise(k_video, (b * c.n_future * c.n_tokens * mul, c.latent_channels), c.diffusion)
        video_eps = lambda x, t, cond: self.net.apply(params, x, t, cond, method=SVANet.video_eps)  # noqa: E731
        per_token = (diffusion.epsilon_loss(video_eps, x0, zt, k_video, c.diffusion, draws=(t[:rows], noise[:rows]))
                     if rows else jnp.zeros((0,), jnp.float32))  # no window in a video mode: no video head
        video_loss = _weighted_mean(per_token, jnp.repeat(video_w, mul))

        action_mode = (mode == MODE_POLICY) | (mode == MODE_INVERSE) | (mode == MODE_FULL)
        action_w = jnp.repeat(action_mode.astype(jnp.float32), c.action_chunk)
        cond = self.net.apply(params, z, method=SVANet.action_cond).reshape(b * c.action_chunk, -1)
        action_eps = lambda x, t, cc: self.net.apply(params, x, t, cc, method=SVANet.action_eps)  # noqa: E731
        per_action = diffusion.epsilon_loss(
            action_eps,
            jnp.repeat(actions.reshape(-1, c.action_dim), mul, axis=0),
            jnp.repeat(cond, mul, axis=0),
            k_action,
            c.action_diffusion,
        )
        action_loss = _weighted_mean(per_action, jnp.repeat(action_w, mul))

        total = video_loss + c.action_loss_weight * action_loss
        metrics = {
            "loss": total,
            "video_loss": video_loss,
            "action_loss": action_loss,
            "masked_fraction": jnp.mean(future_mask.astype(jnp.float32)),
        }
        # The same losses split by mode (0 when no window of the batch is in that mode).
        per_window = lambda w, n: jnp.repeat(jnp.repeat(w, n), mul)  # noqa: E731  (B,) -> the loss's layout
        for m in VIDEO_LOSS_MODES:
            w = per_window(mode[:nv] == m, c.n_future * c.n_tokens) * jnp.repeat(video_w, mul)
            metrics[f"video_loss/{MODES[m]}"] = _weighted_mean(per_token, w)
        for m in (MODE_POLICY, MODE_INVERSE, MODE_FULL):
            metrics[f"action_loss/{MODES[m]}"] = _weighted_mean(per_action, per_window(mode == m, c.action_chunk))
        return total, metrics

    # --------------------------------------------------------------- inference
    def _z(self, params, history, future, trace, lang, future_mask, lang_visible: bool, proprio=None) -> Array:
        b = history.shape[0]
        c = self.cfg
        return self.net.apply(
            params,
            history,
            future,
            trace,
            jnp.zeros((b, c.action_chunk, c.action_dim)),
            lang,
            future_mask,
            jnp.zeros((b,), bool),
            jnp.zeros((b,), bool),
            jnp.full((b,), lang_visible),
            False,
            proprio,
            method=SVANet.tokens_to_z,
        )

    def _z_guided(self, params, history, future, trace, lang, future_mask, proprio=None):
        """z with the text (and, when guiding, z with the null text as a pair)."""
        z = self._z(params, history, future, trace, lang, future_mask, True, proprio)
        if self.cfg.cfg_scale == 1.0:
            return z
        return z, self._z(params, history, future, trace, lang, future_mask, False, proprio)

    def _sample_actions(self, params, z, key) -> Array:
        c = self.cfg
        cond = jax.tree.map(
            lambda zz: self.net.apply(params, zz, method=SVANet.action_cond).reshape(-1, c.action_head.feature_dim), z
        )
        eps = _guided(lambda x, t, cc: self.net.apply(params, x, t, cc, method=SVANet.action_eps), c.cfg_scale)
        b = jax.tree.leaves(z)[0].shape[0]
        a = diffusion.sample(
            eps, cond, (b * c.action_chunk, c.action_dim), key, c.action_diffusion, c.action_temperature
        )
        return a.reshape(b, c.action_chunk, c.action_dim)

    def predict_actions(
        self, params: Any, obs_latents: Array, trace_latents: Array | None, lang: Array | None, key: Array,
        proprio: Array | None = None,
    ) -> Array:
        """Fast policy: one transformer pass with every future token masked, then action diffusion only.

        obs_latents (B, h', n, n, C), trace_latents (B, n, n, C) or None, lang (B, text_dim) or None, proprio
        (B, proprio_dim) iff the model has it -> actions (B, chunk, action_dim) in [-1, 1].
        """
        c = self.cfg
        self._check_obs(obs_latents, trace_latents, lang, proprio)
        b = obs_latents.shape[0]
        future = jnp.zeros_like(obs_latents)
        z = self._z_guided(params, obs_latents, future, trace_latents, lang, jnp.ones((b, c.n_tokens), bool), proprio)
        return self._sample_actions(params, z, key)

    def video_mask_schedule(self) -> np.ndarray:
        """(K + 1,) number of still-masked tokens before MaskGIT iteration k (MAR's schedule), ending at 0."""
        c = self.cfg
        n, iters = c.n_tokens, c.num_video_iters
        lens = [n]
        for k in range(iters - 1):
            target = math.floor(n * math.cos(math.pi / 2 * (k + 1) / iters))
            lens.append(max(1, min(lens[-1] - 1, target)))
        return np.asarray(lens + [0], np.int32)

    def predict_video_and_actions(
        self, params: Any, obs_latents: Array, trace_latents: Array | None, lang: Array | None, key: Array,
        proprio: Array | None = None,
    ) -> tuple[Array, Array]:
        """MaskGIT-style video generation, then actions from the last iteration's decoder outputs.

        Iteration k runs the transformer on the current partial future, then
        samples (all frames of) the tokens whose rank in a random per-sample
        order falls between the masked counts of iterations k and k+1, the
        masked fraction following cos(pi/2 * (k+1) / K).
        Returns future latents (B, h, n, n, C), scaled like the inputs (decode
        with vae.decode_latents), and actions (B, chunk, action_dim).
        """
        c = self.cfg
        self._check_obs(obs_latents, trace_latents, lang, proprio)
        b, t, n_tok, ch = obs_latents.shape[0], c.n_future, c.n_tokens, c.latent_channels
        k_order, k_iters, k_action = jax.random.split(key, 3)
        rank = jnp.argsort(jnp.argsort(jax.random.uniform(k_order, (b, n_tok)), axis=-1), axis=-1)
        mask_lens = jnp.asarray(self.video_mask_schedule())
        eps = _guided(lambda x, tt, cc: self.net.apply(params, x, tt, cc, method=SVANet.video_eps), c.cfg_scale)
        flat = lambda zz: zz.reshape(-1, zz.shape[-1])  # noqa: E731

        def iteration(k, state):
            future, _ = state
            masked = rank < mask_lens[k]
            z = self._z_guided(params, obs_latents, future.reshape(obs_latents.shape), trace_latents, lang, masked,
                               proprio)
            new = diffusion.sample(
                eps, jax.tree.map(flat, z), (b * t * n_tok, ch), jax.random.fold_in(k_iters, k),
                c.diffusion, c.video_temperature,
            ).reshape(b, t, n_tok, ch)
            reveal = masked & ~(rank < mask_lens[k + 1])
            return jnp.where(reveal[:, None, :, None], new, future), z

        z0 = jnp.zeros((b, t, n_tok, c.transformer.width))
        z0 = z0 if c.cfg_scale == 1.0 else (z0, z0)
        future, z_last = jax.lax.fori_loop(0, c.num_video_iters, iteration, (jnp.zeros((b, t, n_tok, ch)), z0))
        actions = self._sample_actions(params, z_last, k_action)
        return future.reshape(obs_latents.shape), actions


def encode_window_images(
    vae_params: Any, vae_cfg: vae_lib.VAEConfig, latent_scale: float, batch: dict[str, Array], key: Array | None = None,
    cached: tuple[str, ...] = (),
) -> dict[str, Array]:
    """Image batch -> the latent batch contract: ``history``/``future`` (B, frames, H, W, 3) and
    ``trace`` (B, H, W, 3) in [-1, 1] become scaled VAE latents; other fields pass through.

    Uses the posterior mean, or posterior draws when key is given (UVA trains on draws).
    Fields named in ``cached`` already hold the VAE's posterior moments (..., n, n, 2C) from the
    latent cache (:mod:`sva_jax.data.latents`) and are only drawn from and scaled.
    """
    from sva_jax.data import latents as latents_lib

    out = dict(batch)
    names = [n for n in ("history", "future", "trace") if n in batch]
    keys = [None] * len(names) if key is None else list(jax.random.split(key, len(names)))
    for name, k in zip(names, keys):
        if name in cached:
            out[name] = latents_lib.draw(batch[name], k) * latent_scale
        else:
            out[name] = vae_lib.encode_latents(vae_params, batch[name], vae_cfg, latent_scale, k)
    return out
