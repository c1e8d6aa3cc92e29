"""The paper's scale end to end with random weights: Qwen2.5-VL-3B width + PointACT-L, each step timed.

1. Writes a random-weight model directory from the published Qwen2.5-VL-3B-Instruct configuration
   (LLM hidden 2048, 36 layers, 16 heads, 2 KV heads, MLP 11008, vocabulary 151936; ViT 32 blocks at
   1280, merged to 2048) as bf16 safetensors shards, built on the meta device and filled shard by
   shard (at most one shard in memory), plus the Qwen tokenizer of the offline tiny build
   (:func:`pointact.vlm.tiny.make_qwen_tokenizer`) and the Qwen2.5-VL image processor.
2. Loads it through ``VLMConfig(model_path=DIR)`` -- the ``from_pretrained`` path a user takes with
   the real weights -- inside PointACT-L (Concerto-large PTv3 shapes) at the paper's input: one
   256 x 256 view, <= 4096 points (1 cm voxels), chunk 16.
3. Times, with the peak resident memory of each step (``VmHWM``, reset between steps): one VLM
   feature extraction; one expert training step (frozen VLM: its tokens as input; autocast as
   ``--autocast``, AdamW); one inference (VLM + expert); a checkpoint save, a load, and one request
   to a ``pointact serve`` process.
4. Measures the expert's activation memory per sample (the bytes autograd saves for backward at
   batch 1 and 2) and turns it into the GPU memory and gradient-accumulation setting of the paper's
   batch of 128 on 2 GPUs.

Full scale (about 7.5 GB of weights on disk and in memory, ~14 GB peak)::

    python benchmarks/paper_scale.py --out outputs/paper_scale

Reduced depth at full width (the ``slow`` test): ``--llm-layers 2 --vit-depth 2 --points 1024``.
Prints one JSON object, also written to ``<out>/paper_scale.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

#: Qwen2.5-VL-3B-Instruct's published configuration (config.json of the release).
QWEN25_VL_3B_TEXT = {
    "vocab_size": 151936, "hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36,
    "num_attention_heads": 16, "num_key_value_heads": 2, "max_position_embeddings": 128000,
    "rms_norm_eps": 1e-6, "hidden_act": "silu", "sliding_window": 32768, "max_window_layers": 70,
    "rope_parameters": {"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [16, 24, 24]},
    "bos_token_id": 151643, "eos_token_id": 151645,
}
QWEN25_VL_3B_VISION = {
    "depth": 32, "hidden_size": 1280, "intermediate_size": 3420, "num_heads": 16, "in_chans": 3,
    "out_hidden_size": 2048, "patch_size": 14, "spatial_merge_size": 2, "temporal_patch_size": 2,
    "window_size": 112, "fullatt_block_indexes": [7, 15, 23, 31], "tokens_per_second": 2, "hidden_act": "silu",
}
GIB = 1024**3


def qwen25_vl_3b_config(llm_layers: int = 36, vit_depth: int = 32):
    """The published 3B configuration as a ``Qwen2_5_VLConfig`` (``llm_layers`` / ``vit_depth`` < full: shallower)."""
    from transformers import Qwen2_5_VLConfig

    text = {**QWEN25_VL_3B_TEXT, "num_hidden_layers": llm_layers}
    full_att = [i for i in QWEN25_VL_3B_VISION["fullatt_block_indexes"] if i < vit_depth] or [vit_depth - 1]
    vision = {**QWEN25_VL_3B_VISION, "depth": vit_depth, "fullatt_block_indexes": full_att}
    cfg = Qwen2_5_VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True, image_token_id=151655,
                           video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653)
    cfg.dtype = "bfloat16"
    return cfg


def _init_tensor(key: str, shape: tuple[int, ...], gen) -> object:
    import torch

    if key.endswith("bias"):
        return torch.zeros(shape, dtype=torch.bfloat16)
    if len(shape) == 1:  # RMSNorm / LayerNorm scales
        return torch.ones(shape, dtype=torch.bfloat16)
    return torch.empty(shape, dtype=torch.bfloat16).normal_(0.0, 0.02, generator=gen)


def write_random_model_dir(out: Path, llm_layers: int = 36, vit_depth: int = 32, shard_gib: float = 2.0,
                           seed: int = 0) -> dict:
    """Write a random-weight Qwen2.5-VL directory (bf16 safetensors shards + index, config, tokenizer,
    image processor) into ``out``; the model is built on the meta device, each shard filled, written
    and freed before the next. Returns ``{"params", "bytes", "shards", "seconds"}``."""
    import torch
    from safetensors.torch import save_file
    from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2VLImageProcessorPil

    from pointact.vlm.tiny import make_qwen_tokenizer

    start = time.perf_counter()
    cfg = qwen25_vl_3b_config(llm_layers, vit_depth)
    with torch.device("meta"):
        model = Qwen2_5_VLForConditionalGeneration(cfg)
    shapes = [(k, tuple(v.shape)) for k, v in model.state_dict().items()
              if not (cfg.tie_word_embeddings and k == "lm_head.weight")]  # tied to the embedding
    del model
    limit = shard_gib * GIB
    plan: list[list[tuple[str, tuple[int, ...]]]] = [[]]
    size = 0
    for key, shape in shapes:
        nbytes = 2 * math.prod(shape)
        if plan[-1] and size + nbytes > limit:
            plan.append([])
            size = 0
        plan[-1].append((key, shape))
        size += nbytes
    out.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(seed)
    weight_map, total = {}, 0
    for i, group in enumerate(plan):
        name = f"model-{i + 1:05d}-of-{len(plan):05d}.safetensors"
        shard = {key: _init_tensor(key, shape, gen) for key, shape in group}
        save_file(shard, str(out / name), metadata={"format": "pt"})
        total += sum(t.numel() * 2 for t in shard.values())
        weight_map.update(dict.fromkeys(shard, name))
        del shard
        gc.collect()
    (out / "model.safetensors.index.json").write_text(json.dumps({"metadata": {"total_size": total},
                                                                  "weight_map": weight_map}, indent=1))
    cfg.save_pretrained(out)
    make_qwen_tokenizer().save_pretrained(out)
    Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=28 * 28 * 1280).save_pretrained(out)
    return {"params": total // 2, "bytes": total, "shards": len(plan), "seconds": round(time.perf_counter() - start, 1)}


def full_qwen25_vl_3b_backbone_bytes() -> int:
    """bf16 bytes of the full Qwen2.5-VL-3B backbone (ViT + LLM, no LM head), counted on the meta device."""
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    with torch.device("meta"):
        model = Qwen2_5_VLForConditionalGeneration(qwen25_vl_3b_config())
    return 2 * sum(p.numel() for p in model.model.parameters())


# ---- measurement helpers ----


def _reset_peak() -> None:
    """Reset this process's VmHWM to its current RSS (Linux ``clear_refs`` 5)."""
    with contextlib.suppress(OSError):
        Path("/proc/self/clear_refs").write_text("5")


def _status_mib(field: str, pid: str = "self") -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


class Step:
    """``with Step(results, "name"):`` records seconds and the peak RSS (MiB) of the block; on a CUDA
    ``device`` also the peak GPU memory allocated in it (``peak_gpu_mib``), with the kernels synchronised
    at both ends so that the seconds are the GPU's."""

    def __init__(self, results: dict, name: str, device: str = "cpu") -> None:
        self.results, self.name, self.cuda = results, name, device.startswith("cuda")

    def __enter__(self) -> Step:
        gc.collect()
        _reset_peak()
        if self.cuda:
            import torch

            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            import torch

            torch.cuda.synchronize()
        row = {"seconds": round(time.perf_counter() - self.start, 3),
               "peak_rss_mib": _status_mib("VmHWM"), "rss_after_mib": _status_mib("VmRSS")}
        if self.cuda:
            row["peak_gpu_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
        self.results[self.name] = row
        print(f"[paper_scale] {self.name}: {row}", file=sys.stderr, flush=True)


def _rate(fn, repeats: int, device: str) -> dict:
    """Median / min seconds of ``repeats`` calls of ``fn`` (after one warm-up call) and the median rate in Hz."""
    import torch

    cuda = device.startswith("cuda")
    fn()
    times = []
    for _ in range(repeats):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    median = float(np.median(times))
    return {"repeats": repeats, "median_s": round(median, 4), "min_s": round(min(times), 4),
            "hz": round(1.0 / median, 4)}


def _observation(points_side: int, rng: np.random.Generator, image_size: int = 256) -> dict:
    """One raw front-camera RGB-D observation: a 256 x 256 view and a bumpy table seen from 1 m above,
    which at 1 cm voxels gives more than ``points`` points."""
    from pointact.geometry import look_at, make_intrinsics

    n = image_size
    K = make_intrinsics(0.5 * n, 0.5 * n, (n - 1) / 2, (n - 1) / 2).astype(np.float32)
    T = look_at(np.array([0.0, -0.3, 1.0]), np.array([0.0, 0.0, 0.0])).astype(np.float32)
    v, u = np.mgrid[0:n, 0:n].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
    s = -T[2, 3] / rays[..., 2]
    depth = (s * (1.0 + 0.02 * np.sin(u / 7.0) * np.cos(v / 5.0))).astype(np.float32)
    return {"images": {"front": rng.integers(0, 256, (n, n, 3), dtype=np.uint8)}, "depths": {"front": depth},
            "K_cam": {"front": K}, "T_world_cam": {"front": T}, "state": rng.normal(size=8).astype(np.float32),
            "instruction": "put the red block on the green plate"}


def _saved_bytes(fn) -> int:
    """Bytes of the distinct tensor storages autograd saves for backward while ``fn()`` runs forward."""
    import torch

    seen: dict[int, int] = {}

    def pack(t):
        try:
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
        except (RuntimeError, NotImplementedError):
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = fn()
    del loss
    return sum(seen.values())


def gpu_plan(trainable_params: int, frozen_vlm_bytes: int, act_bytes_per_sample: float, gpu_gib: float = 80.0,
             gpus: int = 2, global_batch: int = 128, reserve_gib: float = 6.0) -> dict:
    """The GPU memory of the paper's run and the gradient accumulation it needs.

    Per GPU: the frozen VLM in bf16, the expert's fp32 weights + gradients + AdamW moments (16 bytes a
    parameter), ``reserve_gib`` for the CUDA context, the VLM's transient inference activations and
    allocator slack (ours), and the expert's activations, ``b x act_bytes_per_sample`` for a micro-batch b.
    """
    per_gpu = global_batch // gpus
    fixed = frozen_vlm_bytes + 16 * trainable_params + reserve_gib * GIB
    room = gpu_gib * GIB - fixed
    b_max = max(0, int(room // act_bytes_per_sample))
    accum = next((d for d in range(1, per_gpu + 1) if per_gpu % d == 0 and per_gpu // d <= b_max), None)
    micro = per_gpu // accum if accum else 0
    return {
        "gpu_gib": gpu_gib, "gpus": gpus, "global_batch": global_batch, "per_gpu_batch": per_gpu,
        "frozen_vlm_gib": round(frozen_vlm_bytes / GIB, 2),
        "expert_weights_grads_adamw_gib": round(16 * trainable_params / GIB, 2),
        "reserve_gib": reserve_gib, "activations_gib_per_sample": round(act_bytes_per_sample / GIB, 3),
        "max_micro_batch": b_max, "grad_accum_steps": accum, "micro_batch": micro,
        "peak_gib_at_micro_batch": round((fixed + micro * act_bytes_per_sample) / GIB, 1) if accum else None,
        "all_64_at_once_gib": round((fixed + per_gpu * act_bytes_per_sample) / GIB, 1),
    }


def _serve_request(ckpt: Path, obs: dict, repo: Path) -> dict:
    """Start ``pointact serve CKPT``, send one observation, return timings and the server's peak RSS."""
    import websockets.sync.client

    from pointact.client import packb, unpackb
    from pointact.serve.process import ServerProcess, python_module_argv

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(repo / "src"), os.environ.get("PYTHONPATH", "")])}
    argv = python_module_argv("pointact.cli.main", "serve", str(ckpt), "--port", "0")
    start = time.perf_counter()
    with ServerProcess(argv, ready_timeout_s=1800, cwd=repo, env=env) as srv:
        ready = time.perf_counter() - start
        with websockets.sync.client.connect(f"ws://127.0.0.1:{srv.port}", proxy=None, max_size=None) as ws:
            unpackb(ws.recv(timeout=60))
            t0 = time.perf_counter()
            ws.send(packb(obs))
            answer = ws.recv(timeout=1800)
            request = time.perf_counter() - t0
        peak = _status_mib("VmHWM", str(srv.proc.pid))
    if isinstance(answer, str):
        raise RuntimeError(f"pointact serve answered an error: {answer}")
    actions = unpackb(answer)["actions"]
    return {"server_ready_seconds": round(ready, 1), "request_seconds": round(request, 3),
            "server_peak_rss_mib": peak, "actions_shape": list(np.asarray(actions).shape)}


def run(args: argparse.Namespace) -> dict:
    import torch

    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import Preprocessor, build_processor, write_processor
    from pointact.geometry import PointCloudConfig
    from pointact.policy import PointACTConfig, make_policy
    from pointact.vlm.config import VLMConfig

    torch.set_num_threads(args.threads)
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"paper_scale: --device {device} but torch.cuda.is_available() is False; use --device cpu")
    out = Path(args.out)
    model_dir = out / "qwen2_5_vl_3b_random"
    results: dict = {"machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "torch": torch.__version__,
                                 "load_average_at_start": os.getloadavg()[0],
                                 "gpu": torch.cuda.get_device_name(0) if device.startswith("cuda") else None},
                     "args": vars(args), "steps": {}}
    steps = results["steps"]
    if not (model_dir / "model.safetensors.index.json").is_file() or args.rebuild:
        shutil.rmtree(model_dir, ignore_errors=True)
        with Step(steps, "write_random_model_dir", device):
            results["model_dir"] = write_random_model_dir(model_dir, args.llm_layers, args.vit_depth)
    pc = PointCloudConfig(cameras=("front",), voxel_size_m=0.01, max_points=args.points, features="xyz_rgb_normal")
    cfg = PointACTConfig.large(point_cloud=pc, chunk_size=16, n_action_steps=8, state_dim=8, action_dim=7,
                               cross_attn_points=False, vlm=VLMConfig(model_path=str(model_dir), image_size=256,
                                                                      dtype="bfloat16"))
    with Step(steps, "load_vlm_and_build_pointact_l", device):
        torch.manual_seed(0)
        policy = make_policy(cfg).to(device)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    vlm_bytes = sum(p.numel() * p.element_size() for p in policy.vlm_backbone.parameters())
    results["model"] = {"trainable_params": trainable, "frozen_vlm_params": sum(
        p.numel() for p in policy.vlm_backbone.parameters()), "frozen_vlm_bytes": vlm_bytes,
        "llm_layers": args.llm_layers, "vit_depth": args.vit_depth}
    processor = build_processor(cfg, DataConfig(vlm_cameras=("front",)))
    rng = np.random.default_rng(0)
    obs = _observation(args.points, rng)
    pre = Preprocessor(processor)
    batch = _on(pre.batch([obs]), device)
    results["input"] = {"points": int(batch["coord"].shape[0]), "image": list(batch["images"][0][0].shape)}

    for name in ("vlm_feature_extraction_first", "vlm_feature_extraction"):  # the first call warms up
        with Step(steps, name, device), torch.no_grad():
            tokens, mask = policy.vlm_backbone.encode(batch["images"], list(batch["instruction"]))
    results["input"]["vlm_tokens"] = list(tokens.shape)

    def train_batch(b: int) -> dict:
        many = _on(pre.batch([_observation(args.points, np.random.default_rng(i)) for i in range(b)]), device)
        tok = tokens.float().expand(b, -1, -1).contiguous()
        return {**many, "vlm_tokens": tok, "vlm_mask": mask.expand(b, -1).contiguous(),
                "action": torch.randn(b, 16, 7, device=device),
                "action_is_pad": torch.zeros(b, 16, dtype=torch.bool, device=device)}

    autocast = torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=args.autocast == "bf16")
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=5e-5)
    one = train_batch(1)
    for name in ("expert_train_step_first", "expert_train_step")[: 0 if args.only_activations else 2]:
        with Step(steps, name, device):  # the first allocates AdamW's moments
            with autocast:
                loss, _ = policy(one)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
    del optimizer, one  # AdamW's moments: not needed below
    gc.collect()
    if not args.skip_activations:
        acts = {}
        for b in (1, 2):
            tb = train_batch(b)
            with autocast:
                acts[b] = _saved_bytes(lambda tb=tb, model=policy: model(tb)[0])
        per_sample = acts[2] - acts[1]
        results["activations"] = {"saved_bytes_batch1": acts[1], "saved_bytes_batch2": acts[2],
                                  "per_sample_bytes": per_sample, "autocast": args.autocast}
        # the paper's run holds the whole 36-layer VLM (bf16) whatever depth was measured here
        results["gpu_plan_h100_80gb"] = gpu_plan(trainable, full_qwen25_vl_3b_backbone_bytes(), per_sample)
    if args.only_activations:
        return results
    policy.eval()
    with Step(steps, "inference_vlm_plus_expert", device), autocast:
        chunk = policy.predict_action_chunk(batch)
    results["input"]["chunk"] = list(chunk.shape)
    if args.repeats > 0:  # control rates: the VLM encoded every call, or its tokens reused (`--vlm-reuse-s`)
        reused = {**batch, "vlm_tokens": tokens.float(), "vlm_mask": mask}

        def infer(b, model=policy):
            with torch.no_grad(), autocast:
                model.predict_action_chunk(b)

        results["inference_rate"] = {"vlm_plus_expert": _rate(lambda: infer(batch), args.repeats, device),
                                     "expert_vlm_tokens_reused": _rate(lambda: infer(reused), args.repeats, device)}
        print(f"[paper_scale] inference_rate: {results['inference_rate']}", file=sys.stderr, flush=True)
        del infer, reused  # the closure holds the policy, which must go before the checkpoint load
    if args.skip_serve:
        return results
    ckpt = out / "checkpoint"
    shutil.rmtree(ckpt, ignore_errors=True)
    with Step(steps, "checkpoint_save", device):
        policy.save_pretrained(ckpt)
        write_processor(ckpt, processor)
    results["checkpoint_mib"] = round(sum(f.stat().st_size for f in ckpt.iterdir()) / 2**20, 1)
    del policy
    gc.collect()
    with Step(steps, "checkpoint_load", device):
        loaded = InferencePolicy.from_checkpoint(ckpt)
    del loaded
    gc.collect()
    with Step(steps, "serve_one_request", device):
        results["serve"] = _serve_request(ckpt, obs, Path(__file__).resolve().parents[1])
    return results




STEP_LABELS = {
    "write_random_model_dir": "write the random-weight model directory (bf16 shards, one in memory at a time)",
    "load_vlm_and_build_pointact_l": "load the VLM through `from_pretrained` + build PointACT-L",
    "vlm_feature_extraction_first": "VLM feature extraction, first call",
    "vlm_feature_extraction": "VLM feature extraction",
    "expert_train_step_first": "expert training step, first (allocates AdamW's moments)",
    "expert_train_step": "expert training step (frozen VLM, its tokens as input; forward + backward + AdamW)",
    "inference_vlm_plus_expert": "one inference (VLM + expert)",
    "checkpoint_save": "checkpoint save",
    "checkpoint_load": "checkpoint load (`InferencePolicy.from_checkpoint`)",
    "serve_one_request": "`pointact serve`: start + one request",
}


def markdown(results: dict) -> str:
    """The run's JSON as markdown: one row per step (seconds, peak memory), the inference rates and the GPU plan."""
    gpu = results["machine"].get("gpu")
    model = results["model"]
    lines = [f"{model['llm_layers']} LLM layers, {model['vit_depth']} ViT blocks; "
             f"{results['input']['points']} points; expert autocast {results['args']['autocast']}; "
             f"{gpu or results['machine']['cpu']}", "",
             "| step | seconds | peak RSS (MiB) |" + (" peak GPU (MiB) |" if gpu else ""),
             "| --- | ---: | ---: |" + (" ---: |" if gpu else "")]
    for name, row in results["steps"].items():
        peak = f"{row['peak_rss_mib']:.0f}"
        if name == "serve_one_request" and results.get("serve", {}).get("server_peak_rss_mib"):
            peak = f"{results['serve']['server_peak_rss_mib']:.0f} (the server)"
        cells = [STEP_LABELS.get(name, name), f"{row['seconds']:.1f}", peak]
        if gpu:
            cells.append(f"{row.get('peak_gpu_mib', 0):.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    for mode, rate in results.get("inference_rate", {}).items():
        lines.append(f"\ninference, {mode.replace('_', ' ')}: {rate['hz']:.3g} Hz "
                     f"(median {rate['median_s']:.3f} s over {rate['repeats']})")
    plan = results.get("gpu_plan_h100_80gb")
    if plan:
        lines.append(f"\nbatch {plan['global_batch']} on {plan['gpus']} x {plan['gpu_gib']:.0f} GB: "
                     f"{plan['activations_gib_per_sample']} GiB of activations a sample -> micro-batch "
                     f"{plan['micro_batch']} x grad_accum_steps {plan['grad_accum_steps']} "
                     f"({plan['peak_gib_at_micro_batch']} GiB per GPU)")
    return "\n".join(lines) + "\n"


def _on(batch: dict, device: str) -> dict:
    """The batch's tensors on ``device`` (images and strings stay on the host: the VLM processor reads them there)."""
    import torch

    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _cpu_model() -> str:
    from pointact.cpu import cpu_model  # imports torch: kept out of the module's import

    return cpu_model()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="outputs/paper_scale", help="model directory, checkpoint and JSON go here")
    parser.add_argument("--llm-layers", type=int, default=36, help="LLM depth (36 = Qwen2.5-VL-3B)")
    parser.add_argument("--vit-depth", type=int, default=32, help="ViT depth (32 = Qwen2.5-VL-3B)")
    parser.add_argument("--points", type=int, default=4096, help="max points of the cloud (the paper: 4096)")
    parser.add_argument("--autocast", choices=("bf16", "fp32"), default="bf16",
                        help="expert training / inference precision (the paper's run: bf16 autocast)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (on a GPU: the paper's bf16 autocast)")
    parser.add_argument("--repeats", type=int, default=0,
                        help="also time N inferences each with the VLM encoded and with its tokens reused (Hz)")
    parser.add_argument("--skip-serve", action="store_true",
                        help="stop after the inference timings (no checkpoint save / load / pointact serve)")
    parser.add_argument("--only-activations", action="store_true",
                        help="load, extract the VLM features and measure the expert's activations (the GPU plan) only")
    parser.add_argument("--skip-activations", action="store_true",
                        help="no activation measurement and GPU plan (it holds a batch of 2's saved tensors, ~4 GB "
                             "more at 4096 points; the expert's activations do not depend on the VLM's depth)")
    parser.add_argument("--rebuild", action="store_true", help="rewrite the model directory even if present")
    parser.add_argument("--markdown", metavar="JSON", help="print a finished run's paper_scale.json as markdown and exit")
    args = parser.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(Path(args.markdown).read_text())), end="")
        return 0
    results = run(args)
    text = json.dumps(results, indent=1)
    (Path(args.out) / "paper_scale.json").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
