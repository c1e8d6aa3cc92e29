"""EO1 / EO1+Point: flow matching inside a fine-tuned Qwen2.5-VL (the paper's monolithic baselines).

One sequence per sample runs through transformers' Qwen2.5-VL language model (trainable; the vision
tower is frozen)::

    [chat prompt (system, user turn with the image tokens and the instruction, assistant turn) ;
     state token ; (EO1+Point) last-stage PTv3 point tokens ; H noised action tokens]

- Image tokens: the frozen ViT's merged patch features scattered into the ``<|image_pad|>``
  positions of the prompt (as ``Qwen2_5_VLModel.forward`` does), 3-D M-RoPE positions from
  ``get_rope_index``. Everything appended after the prompt takes consecutive text positions.
- Batching without per-sample loops: prompts, state and point tokens are concatenated right-padded,
  then *left-packed* by one stable sort of the validity mask, so every sample's prefix ends in the
  same column ``T - 1`` and the H action tokens occupy columns ``T .. T+H-1`` for the whole batch.
  Pad keys are masked; every pad query attends to itself only (no fully masked rows).
- Attention: causal over the prefix; action tokens see the whole (valid) prefix and each other
  causally (``action_attention="causal"``, EO-1's released code: actions are ordinary tokens of the
  causal sequence) or all of the chunk (``"bidirectional"``). The prefix never sees actions, so its
  keys and values do not depend on the flow step.
- Flow matching (shared with GR00T(arch), ``policy.flow_matching``): ``x_τ = τ·a + (1-τ)·ε``, target
  ``a - ε``, loss MSE over valid chunk steps. Inference: the ViT and the prefix run once, their
  per-layer keys/values are kept (:class:`PrefixKVCache`), and each of ``num_inference_steps`` Euler
  steps runs only the H action tokens through the LLM against that cache.
"""

from __future__ import annotations

import inspect
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from pointact.policy.base import Policy, PolicyContext, load_ptv3_into
from pointact.policy.eo1.configuration_eo1 import EO1Config
from pointact.policy.flow_matching import euler_integrate, flow_interpolate, inference_noise, sample_flow_time
from pointact.policy.layers import masked_mean, packed_to_padded, timestep_embedding
from pointact.ptv3.structure import grid_sample

__all__ = ["EO1Policy", "EO1Prefix", "EO1Projections", "PrefixKVCache", "qwen25vl_3b_hf_config"]

_DTYPES = {"bfloat16": torch.bfloat16, "float32": torch.float32}


def qwen25vl_3b_hf_config():
    """The architecture of ``Qwen/Qwen2.5-VL-3B-Instruct`` (its config.json) as a ``Qwen2_5_VLConfig``.

    For parameter counts and benchmarks at the 3B width without the weights (build on the meta
    device, or with random weights): LLM 36 layers x 2048 (GQA 16 / 2 heads, MLP 11008, vocabulary
    151936, tied embeddings), vision tower 32 blocks x 1280 merged to 2048.
    """
    from transformers import Qwen2_5_VLConfig

    text = {"vocab_size": 151936, "hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36,
            "num_attention_heads": 16, "num_key_value_heads": 2, "max_position_embeddings": 128000,
            "rms_norm_eps": 1e-6, "max_window_layers": 70, "use_sliding_window": False,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [16, 24, 24]},
            "bos_token_id": 151643, "eos_token_id": 151645}
    vision = {"depth": 32, "hidden_size": 1280, "intermediate_size": 3420, "num_heads": 16, "out_hidden_size": 2048,
              "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2, "window_size": 112,
              "fullatt_block_indexes": [7, 15, 23, 31], "tokens_per_second": 2}
    return Qwen2_5_VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True,
                            image_token_id=151655, video_token_id=151656, vision_start_token_id=151652,
                            vision_end_token_id=151653)


class PrefixKVCache:
    """Per-layer keys/values of the prefix, recorded once and then reused read-only.

    Duck-types the ``update(key, value, layer_idx, ...)`` call transformers' attention layers make
    on a cache: while ``recording`` it stores each layer's ``(B, kv_heads, T, head_dim)`` keys and
    values; afterwards it returns ``[prefix; new]`` without storing, so the prefix is never copied
    or cropped between denoising steps.
    """

    def __init__(self) -> None:
        self.keys: dict[int, torch.Tensor] = {}
        self.values: dict[int, torch.Tensor] = {}
        self.recording = True

    def update(self, key: torch.Tensor, value: torch.Tensor, layer_idx: int, *args: Any, **kwargs: Any):
        if self.recording:
            self.keys[layer_idx], self.values[layer_idx] = key, value
            return key, value
        return torch.cat([self.keys[layer_idx], key], 2), torch.cat([self.values[layer_idx], value], 2)

    def get_seq_length(self, layer_idx: int = 0) -> int:
        return 0 if layer_idx not in self.keys else int(self.keys[layer_idx].shape[2])


class EO1Prefix:
    """The left-packed prefix of a batch.

    ``embeds (B, T, D)`` in the LLM dtype, ``valid (B, T)`` bool, ``position_ids (3, B, T)`` M-RoPE,
    ``next_position (B,)`` the first position after each sample's prefix.
    """

    def __init__(self, embeds: torch.Tensor, valid: torch.Tensor, position_ids: torch.Tensor,
                 next_position: torch.Tensor):
        self.embeds, self.valid, self.position_ids, self.next_position = embeds, valid, position_ids, next_position


class EO1Projections(nn.Module):
    """What EO1 adds to the language model of width ``D``: state / action in- and output projections,
    and for EO1+Point the PTv3 encoder with its point projector.

    ``state_proj``: Linear(S, D); ``action_in``: Linear(A, D); ``action_time``: MLP([a; sinusoid(τ)] 2D -> D);
    ``action_out``: Linear(D, A); ``point_encoder`` (encoder stages) + ``point_proj``: LN, Linear(C_last, D),
    GELU, Linear(D, D).
    """

    def __init__(self, cfg: EO1Config, d: int):
        super().__init__()
        a = cfg.action_dim
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.action_in = nn.Linear(a, d)
        self.action_time = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_out = nn.Linear(d, a)
        self.point_encoder = None
        if cfg.use_points:
            from pointact.ptv3 import PointTransformerV3

            self.point_encoder = PointTransformerV3(cfg.ptv3)
            if cfg.pretrained_ptv3_path:
                load_ptv3_into(self.point_encoder, cfg.pretrained_ptv3_path)
            w = cfg.ptv3.enc_channels[-1]
            self.point_proj = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, d), nn.GELU(), nn.Linear(d, d))


class EO1Policy(Policy):
    """EO1 (``use_points=False``) / EO1+Point (``use_points=True``), see the module docstring."""

    config_class = EO1Config

    def __init__(self, config: EO1Config):
        super().__init__(config)
        cfg = self.config
        del self.vlm_proj  # the base class's context projection: EO1 feeds the LLM itself
        model = self.vlm_backbone.model
        text = model.config.text_config
        if "sliding_attention" in set(text.layer_types):
            raise ValueError("EO1 supports Qwen2.5-VL configs without sliding-window layers (use_sliding_window=False)")
        self._layer_types = sorted(set(text.layer_types))
        self._attn_impl = text._attn_implementation or "sdpa"
        self._cache_kw = "cache" if "cache" in inspect.signature(type(self.lm).forward).parameters else "past_key_values"
        d = int(text.hidden_size)
        self.hidden_size = d
        model.visual.requires_grad_(False)  # the vision tower stays frozen, the LLM is fine-tuned
        model.visual.eval()
        if cfg.vision_dtype is not None:
            model.visual.to(_DTYPES[cfg.vision_dtype])
        self.io = EO1Projections(cfg, d)
        if cfg.gradient_checkpointing:
            self.gradient_checkpointing_enable()

    # ------------------------------------------------------------------------------ plumbing
    @property
    def device(self) -> torch.device:
        return self.io.state_proj.weight.device

    @property
    def lm(self) -> nn.Module:
        """transformers' ``Qwen2_5_VLTextModel`` inside the backbone (trainable)."""
        return self.vlm_backbone.model.language_model

    @property
    def llm_dtype(self) -> torch.dtype:
        return self.lm.embed_tokens.weight.dtype

    def train(self, mode: bool = True) -> EO1Policy:
        super().train(mode)
        self.vlm_backbone.model.visual.eval()  # frozen: never in training mode
        return self

    def gradient_checkpointing_enable(self) -> None:
        """Recompute each LLM decoder layer in backward (transformers' own checkpointing)."""
        kwargs = {"use_reentrant": False}
        if hasattr(self.lm, "activation_checkpointing_enable"):  # transformers >= 5 (the old name is deprecated)
            self.lm.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
        else:
            self.lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)

    def _validate(self, batch: dict[str, Any], training: bool) -> None:
        if "vlm_tokens" in batch:
            raise ValueError(
                "EO1 fine-tunes its LLM, so precomputed vlm_tokens (a frozen-VLM feature cache) cannot stand in "
                "for it: pass 'images' and 'instruction' and unset vlm_cache_dir"
            )
        super()._validate(batch, training)

    def encode_vlm(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        raise ValueError("EO1 has no separate VLM context: its LLM carries the action tokens (see build_prefix)")

    def build_context(self, batch: dict[str, Any]) -> PolicyContext:
        """``state (B, S)`` normalised, the raw ``images`` / ``instruction`` and (EO1+Point) the cloud."""
        ctx = PolicyContext(
            state=self.state_normalizer.normalize(batch["state"].to(self.device, torch.float32)),
            images=batch.get("images") or [[] for _ in batch["instruction"]],
            instruction=list(batch["instruction"]),
        )
        if self.config.uses_points:
            self.add_point_inputs(ctx, batch)
        return ctx

    # ------------------------------------------------------------------------------ prefix
    def _prompt(self, ctx: PolicyContext) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Chat-prompt embeddings ``(B, Lp, D)`` (image tokens from the frozen ViT), mask ``(B, Lp)``,
        M-RoPE positions ``(3, B, Lp)``."""
        model = self.vlm_backbone.model
        inputs = self.vlm_backbone.prepare_inputs(ctx.images, ctx.instruction)
        ids, mask = inputs["input_ids"], inputs["attention_mask"]
        embeds = model.get_input_embeddings()(ids)  # (B, Lp, D)
        if "pixel_values" in inputs:
            with torch.no_grad(), torch.autocast(self.device.type, enabled=False):  # frozen ViT, its own dtype
                image = model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"], return_dict=True)
            image = torch.cat(list(image.pooler_output), 0).to(embeds.dtype)  # (V * tokens_per_view, D)
            slots = (ids == model.config.image_token_id).unsqueeze(-1)
            embeds = embeds.masked_scatter(slots, image)
            positions, _ = model.get_rope_index(
                input_ids=ids, mm_token_type_ids=inputs["mm_token_type_ids"],
                image_grid_thw=inputs["image_grid_thw"], attention_mask=mask,
            )
        else:
            positions = (mask.cumsum(-1) - 1).clamp_min(0).unsqueeze(0).expand(3, -1, -1)
        return embeds, mask.bool(), positions.to(embeds.device)

    def _point_tokens(self, ctx: PolicyContext) -> tuple[torch.Tensor, torch.Tensor]:
        """Last PTv3 encoder stage, projected to the LLM width: ``(B, Np, D)`` and mask ``(B, Np)``."""
        cfg = self.config
        keep, offset = grid_sample(ctx.coord, ctx.offset, cfg.grid_size_m)  # one point per voxel
        last = self.io.point_encoder.forward_stages(ctx.coord[keep], ctx.feat[keep], offset, cfg.grid_size_m)[-1]
        idx, valid = packed_to_padded(last.offset)
        return self.io.point_proj(last.feat[idx]), valid

    def build_prefix(self, ctx: PolicyContext) -> EO1Prefix:
        """``[prompt; state; (points)]`` per sample, left-packed (see the module docstring)."""
        embeds, valid, positions = self._prompt(ctx)
        b, dt = embeds.shape[0], embeds.dtype
        extra = [self.io.state_proj(ctx.state).unsqueeze(1)]  # (B, 1, D)
        extra_valid = [torch.ones(b, 1, dtype=torch.bool, device=embeds.device)]
        if self.io.point_encoder is not None:
            pts, pmask = self._point_tokens(ctx)
            extra.append(pts)
            extra_valid.append(pmask)
        extra_t = torch.cat(extra, 1).to(dt)  # (B, E, D); valid ones first in each row
        extra_valid_t = torch.cat(extra_valid, 1)
        start = positions.masked_fill(~valid, -1).amax(dim=(0, 2)) + 1  # (B,) first position after the prompt
        ar = torch.arange(extra_t.shape[1], device=embeds.device)
        extra_pos = (start.unsqueeze(1) + ar).unsqueeze(0).expand(3, -1, -1)  # (3, B, E)
        embeds = torch.cat([embeds, extra_t], 1)
        valid = torch.cat([valid, extra_valid_t], 1)
        positions = torch.cat([positions, extra_pos], 2)
        # left-pack: pads first, the valid tokens after them in their original order
        order = torch.sort(valid.to(torch.int8), dim=1, stable=True).indices  # (B, T)
        embeds = torch.gather(embeds, 1, order.unsqueeze(-1).expand_as(embeds))
        valid = torch.gather(valid, 1, order)
        positions = torch.gather(positions, 2, order.unsqueeze(0).expand_as(positions))
        return EO1Prefix(embeds, valid, positions, start + extra_valid_t.sum(1))

    # ------------------------------------------------------------------------------ attention
    def _mask(self, allowed: torch.Tensor) -> dict[str, torch.Tensor]:
        """``allowed (B, Q, K)`` bool -> the per-layer-type mask dict the LLM takes as given."""
        m = allowed.unsqueeze(1)  # (B, 1, Q, K)
        if self._attn_impl != "sdpa":  # eager: additive float mask
            m = torch.zeros(m.shape, dtype=self.llm_dtype, device=m.device).masked_fill(
                ~m, torch.finfo(self.llm_dtype).min)
        return dict.fromkeys(self._layer_types, m)

    def _action_rows(self, valid: torch.Tensor, horizon: int) -> torch.Tensor:
        """What the H action queries may see: ``(B, H, T + H)`` bool."""
        b = valid.shape[0]
        ar = torch.arange(horizon, device=valid.device)
        among = ar.unsqueeze(1) >= ar  # (H, H) causal
        if self.config.action_attention == "bidirectional":
            among = torch.ones_like(among)
        return torch.cat([valid.unsqueeze(1).expand(-1, horizon, -1), among.expand(b, -1, -1)], 2)

    def _prefix_rows(self, valid: torch.Tensor) -> torch.Tensor:
        """What the prefix queries may see: ``(B, T, T)`` bool, causal over valid keys, pads see themselves."""
        ar = torch.arange(valid.shape[1], device=valid.device)
        return ((ar.unsqueeze(1) >= ar) & valid.unsqueeze(1)) | (ar.unsqueeze(1) == ar)

    def _run_lm(self, embeds: torch.Tensor, allowed: torch.Tensor, positions: torch.Tensor,
                cache: PrefixKVCache | None = None) -> torch.Tensor:
        """The LLM's last hidden states ``(B, L, D)`` for ``embeds (B, L, D)``."""
        kwargs = {} if cache is None else {self._cache_kw: cache}
        out = self.lm(inputs_embeds=embeds.to(self.llm_dtype), attention_mask=self._mask(allowed),
                      position_ids=positions, use_cache=False, **kwargs)
        return out.last_hidden_state

    def action_tokens(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Noised actions ``x (B, H, A)`` at times ``tau (B,)`` -> LLM inputs ``(B, H, D)``."""
        a = self.io.action_in(x)
        temb = timestep_embedding(tau * 1000.0, self.hidden_size).to(a.dtype)  # (B, D)
        return self.io.action_time(torch.cat([a, temb.unsqueeze(1).expand_as(a)], -1))

    def _action_positions(self, prefix: EO1Prefix, horizon: int) -> torch.Tensor:
        ar = torch.arange(horizon, device=prefix.valid.device)
        return (prefix.next_position.unsqueeze(1) + ar).unsqueeze(0).expand(3, -1, -1)  # (3, B, H)

    def velocity_full(self, prefix: EO1Prefix, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Velocity ``(B, H, A)`` from one LLM pass over ``[prefix; action tokens]`` (training; no cache)."""
        h = x.shape[1]
        tokens = torch.cat([prefix.embeds, self.action_tokens(x, tau).to(prefix.embeds.dtype)], 1)
        t = prefix.valid.shape[1]
        top = torch.cat([self._prefix_rows(prefix.valid), prefix.valid.new_zeros(x.shape[0], t, h)], 2)
        allowed = torch.cat([top, self._action_rows(prefix.valid, h)], 1)  # (B, T+H, T+H)
        positions = torch.cat([prefix.position_ids, self._action_positions(prefix, h)], 2)
        hidden = self._run_lm(tokens, allowed, positions)[:, t:]
        return self.io.action_out(hidden.float())

    # ------------------------------------------------------------------------------ API
    def compute_loss(
        self, ctx: PolicyContext, action: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.flow_loss(ctx, action, valid)

    def flow_loss(
        self, ctx: PolicyContext, action: torch.Tensor, valid: torch.Tensor,
        tau: torch.Tensor | None = None, noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Flow-matching MSE of normalised ``action (B, H, A)`` over ``valid (B, H)`` steps, at flow times
        ``tau (B,)`` (default ~ Beta(timestep_beta)) from ``noise (B, H, A)`` (default standard normal)."""
        prefix = self.build_prefix(ctx)
        if tau is None:
            tau = sample_flow_time(action.shape[0], self.config.timestep_beta, action.device)  # (B,)
        x, target = flow_interpolate(action, torch.randn_like(action) if noise is None else noise, tau)
        v = self.velocity_full(prefix, x, tau)
        loss = masked_mean(F.mse_loss(v, target, reduction="none"), valid)
        return loss, {"flow_mse": loss}

    def predict_normalized(
        self, ctx: PolicyContext, noise: torch.Tensor | None = None, reuse_prefix_cache: bool = True
    ) -> torch.Tensor:
        """Sampled chunk ``(B, H, A)`` (normalised units) by Euler integration from ``noise (B, H, A)``.

        The ViT and the prefix run once; with ``reuse_prefix_cache`` (default) each step runs only the
        H action tokens against the prefix's keys/values, otherwise the whole sequence is recomputed
        every step (the reference the cache is tested against).
        """
        cfg = self.config
        prefix = self.build_prefix(ctx)
        b, h = ctx.state.shape[0], cfg.chunk_size
        if noise is None:
            noise = inference_noise(b, h, cfg.action_dim, cfg.noise_seed, ctx.state.device)
        if not reuse_prefix_cache:
            return euler_integrate(lambda x, tau: self.velocity_full(prefix, x, tau), noise, cfg.num_inference_steps)
        cache = self.prefix_cache(prefix)
        rows, positions = self._action_rows(prefix.valid, h), self._action_positions(prefix, h)
        return euler_integrate(lambda x, tau: self.velocity_cached(cache, rows, positions, x, tau), noise,
                               cfg.num_inference_steps)

    def prefix_cache(self, prefix: EO1Prefix) -> PrefixKVCache:
        """Run the LLM over the prefix once and keep every layer's keys/values (read-only afterwards)."""
        cache = PrefixKVCache()
        self._run_lm(prefix.embeds, self._prefix_rows(prefix.valid), prefix.position_ids, cache)
        cache.recording = False
        return cache

    def velocity_cached(self, cache: PrefixKVCache, rows: torch.Tensor, positions: torch.Tensor,
                        x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """One Euler step's velocity ``(B, H, A)``: only the H action tokens run, against ``cache``.

        ``rows (B, H, T+H)``: ``_action_rows``; ``positions (3, B, H)``: ``_action_positions``.
        """
        hidden = self._run_lm(self.action_tokens(x, tau), rows, positions, cache)  # (B, H, D)
        return self.io.action_out(hidden.float())

    def sample_actions(self, batch: dict[str, Any], noise: torch.Tensor, reuse_prefix_cache: bool = True) -> torch.Tensor:
        """Like ``predict_action_chunk`` (robot units) with explicit initial noise ``(B, H, A)``."""
        with torch.no_grad():
            ctx = self.build_context(batch)
            out = self.predict_normalized(ctx, noise, reuse_prefix_cache=reuse_prefix_cache)
            return self.action_normalizer.unnormalize(out.float())
