"""Training driver behind train.py: both stages (or one), checkpoints, resume, JSONL log.

Outputs in ``out``:
- ``config.yaml``: the resolved TrainConfig of the run;
- ``log.jsonl``: one JSON object per logged iteration (stage, iteration, loss terms, splats,
  elapsed seconds) and per evaluation (``psnr_test`` on held-out views, sRGB, on the background);
  ``setup`` records (data loading, each stage's set-up, in seconds), a ``done`` record per stage
  (its loop's seconds, peak memory) and a last ``total_seconds`` record (the whole call);
- ``stage1_XXXXXX.pt`` / ``stage2_XXXXXX.pt``: checkpoints every ``checkpoint_every`` iterations
  and at the end of each stage (atomic writes: an interrupted run loses at most one interval);
- ``point_cloud.ply``: the splats after stage 1 (2DGS viewer layout + material fields) and
  ``point_cloud_stage2.ply`` after stage 2; ``envmap_stage{1,2}.exr``: the learned light.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings

import torch

from ..config import to_dict
from ..gaussians import Gaussians2D
from ..metrics import psnr
from ..numerics import linear_to_srgb
from ..raster import set_lowpass
from .checkpoint import (
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from .common import LearnedEnv, TrainData, load_train_data
from .config import TrainConfig
from .stage1 import Stage1Trainer
from .stage2 import Stage2Trainer

__all__ = ["train", "load_trained", "TrainedModel", "COMPAT_KEYS", "checkpoint_lowpass"]

# Config fields a resumed stage must share with its checkpoint (they fix tensor shapes).
COMPAT_KEYS = {
    "stage1": ("sh_degree", "env_height", "env_width", "use_metallic"),
    "stage2": ("env_height", "env_width", "use_metallic"),
}
# Fields whose default changed: a resumed stage keeps what its checkpoint trained with (the value
# here for checkpoints written before the field existed) unless the config sets the same.
_RESUME_KEYS = {"stage1": {}, "stage2": {"light_prior": "texel"}}


class _Log:
    def __init__(self, path: str):
        self.path = path
        self.t0 = time.time()

    def write(self, rec: dict) -> None:
        rec = {**rec, "time": round(time.time() - self.t0, 3)}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")


def _bin_stats(tr) -> dict:
    """Tile-list counters of a trainer's BinCapacity (no wait): renders binned exactly (one sync
    each) and renders whose lists overflowed (no gradient); empty with exact binning."""
    if getattr(tr, "binner", None) is None:
        return {}
    st = tr.binner.stats()
    return {"bin_exact": st["exact"], "bin_overflows": st["overflows"]}


def _host_record(rec: dict, stage: int, iteration: int) -> dict:
    """A step's record with its tensors read back in one transfer (the loop's only wait for the
    device between evaluations, done only where it logs or checkpoints). A non-finite loss stops
    the run before it is checkpointed: Adam would carry the NaN into every parameter."""
    keys = [k for k, v in rec.items() if isinstance(v, torch.Tensor)]
    vals = torch.stack([rec[k].detach().float() for k in keys]).tolist() if keys else []
    out = {**rec, **dict(zip(keys, vals, strict=True))}
    if not math.isfinite(out["loss"]):
        raise RuntimeError(
            f"stage {stage}, iteration {iteration}: the loss is {out['loss']} (terms: "
            f"{ {k: out[k] for k in keys} }); the run stops before checkpointing it. Resume from "
            "the last checkpoint with lower learning rates, or check the data"
        )
    return out


def _sync(device: torch.device) -> None:
    """Wait for the device's queued work (so that a set-up's time includes its kernels)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device: torch.device, reset: bool = False) -> float | None:
    """Peak accelerator memory (MiB) since the last reset; None on CPU or when unsupported."""
    if device.type == "cpu":
        return None
    try:
        if reset:
            torch.accelerator.reset_peak_memory_stats(device)
            return None
        return torch.accelerator.max_memory_allocated(device) / 2**20
    except (AttributeError, RuntimeError):
        return None


def _check_resumable(ckpt: dict, path: str) -> None:
    if "optimizer" not in ckpt:
        raise CheckpointError(
            f"{path}: a model-only checkpoint (no optimizer state, e.g. from scripts/strip_checkpoint.py): "
            "evaluate.py and relight.py read it, but training cannot resume from it; use the run's "
            "original checkpoint or start a fresh output folder"
        )


def _check_compat(ckpt: dict, cfg: TrainConfig, stage: str, path: str) -> None:
    old = (ckpt.get("config") or {}).get(stage, {})
    new = to_dict(cfg)[stage]
    bad = [(k, old.get(k), new[k]) for k in COMPAT_KEYS[stage] if k in old and old[k] != new[k]]
    bad += [(k, old.get(k, v), new[k]) for k, v in _RESUME_KEYS[stage].items() if old.get(k, v) != new[k]]
    if bad:
        desc = ", ".join(f"{stage}.{k}: checkpoint {a!r} vs config {b!r}" for k, a, b in bad)
        raise CheckpointError(
            f"{path}: incompatible with this config ({desc}); use the run's own config.yaml or start a "
            "fresh output folder"
        )


def scene_signature(data: TrainData) -> dict:
    """What a checkpoint's splats were fitted to: the training views' count and a hash of their
    poses (rounded to 1e-4, so a reload of the same scene matches, from a moved folder too), plus
    the image size for the message. Stored in every checkpoint and checked on --resume and before
    stage 2; the size is not compared (the same views at another data.resolution are allowed)."""
    cams = data.train_cams
    h = hashlib.sha1()
    for c in cams:
        m = c.world_to_cam.reshape(-1).detach().double().cpu()
        h.update(torch.round(m * 1e4).to(torch.int64).numpy().tobytes())
    size = [cams[0].width, cams[0].height] if cams else None
    return {"train_views": len(cams), "size": size, "poses_sha1": h.hexdigest()[:16]}


def _check_scene(ckpt: dict, sig: dict, cfg: TrainConfig, path: str) -> None:
    """The checkpoint was trained on this config's scene, i.e. the same training views and poses
    (older checkpoints without a signature pass): stage 2 or a resumed run on another scene's
    splats would run and give nonsense."""
    old = ckpt.get("scene")
    if not old or (old["train_views"], old["poses_sha1"]) == (sig["train_views"], sig["poses_sha1"]):
        return
    was = (ckpt.get("config") or {}).get("data", {})
    raise CheckpointError(
        f"{path}: trained on another scene ({old['train_views']} training views at "
        f"{old['size'][0]}x{old['size'][1]} from data.path {was.get('path')!r}) than this config loads "
        f"({sig['train_views']} views at {sig['size'][0]}x{sig['size'][1]} from data.path "
        f"{cfg.data.path!r}; pose hash {old['poses_sha1']} vs {sig['poses_sha1']}); pass the run's "
        "data.path (its config.yaml) or use a fresh output folder"
    )


@torch.no_grad()
def held_out_psnr(render, data: TrainData, n: int) -> float | None:
    """Mean sRGB PSNR of ``render(cam) -> [H,W,3]`` on the first n test views (None if no test)."""
    if not data.test_cams or n <= 0:
        return None
    vals = []
    for cam, gt in list(zip(data.test_cams, data.test_rgb, strict=True))[:n]:
        vals.append(float(psnr(linear_to_srgb(render(cam)), linear_to_srgb(gt))))
    return sum(vals) / len(vals)


def _progress(total: int, start: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc=desc, disable=quiet, dynamic_ncols=True)


def _require_output_writers() -> None:
    """Fail before training, not after it: each stage ends by writing its learned env as EXR
    (OpenEXR). Without the module a GPU run died after its 15-minute stage 1 (checkpoint kept,
    outputs not written)."""
    try:
        import OpenEXR  # noqa: F401
    except ImportError as e:
        raise ImportError(
            "train needs the 'openexr' package to write the learned environment maps (.exr); "
            "install it with `pip install openexr` (it is a dependency of irgspp)"
        ) from e


def train(
    cfg: TrainConfig,
    out: str,
    device: torch.device,
    stages: str = "all",
    resume: bool = False,
    quiet: bool = False,
) -> dict:
    """Run the stages of ``cfg`` writing into folder ``out``. stages: "all", "1" or "2".

    resume: continue from the latest checkpoint of each stage in ``out`` (a finished stage is
    skipped). Without resume an existing checkpoint of a stage to run is an error (no silent
    overwrite). Returns {"stage1_s": seconds, "stage2_s": seconds, "checkpoint": last path}.
    Every render uses the rasterizer low-pass ``cfg.lowpass`` (the previous default is restored).
    """
    prev = set_lowpass(cfg.lowpass)
    try:
        return _train(cfg, out, device, stages, resume, quiet)
    finally:
        set_lowpass(prev)


def _check_lowpass(ckpt: dict, cfg: TrainConfig, path: str) -> None:
    """A checkpoint's geometry was fitted under its rasterizer low-pass: continuing it under
    another changes what the splats render."""
    old = checkpoint_lowpass(ckpt)
    if old != cfg.lowpass:
        raise CheckpointError(
            f"{path}: trained with lowpass={old!r}, config has lowpass={cfg.lowpass!r}; pass "
            f"lowpass={old} or start a fresh output folder"
        )


def checkpoint_lowpass(ckpt: dict) -> str:
    """The rasterizer low-pass a checkpoint was trained with ("max" before the key existed)."""
    return (ckpt.get("config") or {}).get("lowpass", "max")


def _train(cfg: TrainConfig, out: str, device: torch.device, stages: str, resume: bool, quiet: bool) -> dict:
    from ..config import save_config

    if stages not in ("all", "1", "2"):
        raise ValueError(f"stages must be 'all', '1' or '2', got {stages!r}")
    _require_output_writers()
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(cfg.seed)
    save_config(cfg, os.path.join(out, "config.yaml"))
    log = _Log(os.path.join(out, "log.jsonl"))
    t_start = time.time()
    data = load_train_data(cfg.data, device)
    # Time outside the stages' loops is reported too: data loading, each trainer's set-up (stage 1:
    # the visual-hull init; stage 2: G-buffer caches, the tracer's first BVH) and the total.
    result: dict = {"data_s": time.time() - t_start}
    scene = scene_signature(data)
    log.write({"setup": "data", "seconds": result["data_s"], "views": len(data.train_cams)})
    cfgd = to_dict(cfg)

    if stages in ("all", "1"):
        c1 = cfg.stage1
        prev = latest_checkpoint(out, "stage1")
        if prev and not resume:
            raise FileExistsError(
                f"{out} already holds {os.path.basename(prev)}; pass --resume or use a new --out"
            )
        ck = None
        if prev:
            ck = load_checkpoint(prev, stage="stage1")
            _check_scene(ck, scene, cfg, prev)
            _check_resumable(ck, prev)
            _check_compat(ck, cfg, "stage1", prev)
            _check_lowpass(ck, cfg, prev)
        t_init = time.time()
        tr = Stage1Trainer(c1, data, seed=cfg.seed, checkpoint=ck)
        _sync(device)
        result["stage1_init_s"] = time.time() - t_init
        srec = {"setup": "stage1", "seconds": result["stage1_init_s"], "splats": tr.g.num}
        if tr.init_times:  # a fresh start: its parts (visual hull, shell, orientation, env start, the rest)
            srec["parts"] = {k: round(v, 3) for k, v in tr.init_times.items()}
        log.write(srec)
        _peak_mb(device, reset=True)
        t0 = time.time()
        bar = _progress(c1.iterations, tr.iteration, "stage 1", quiet)
        while tr.iteration < c1.iterations:
            rec = tr.step()
            it = tr.iteration
            bar.update(1)
            if it % cfg.log_every == 0 or it % cfg.checkpoint_every == 0 or it == c1.iterations:
                rec = _host_record(rec, 1, it)
            if it % cfg.log_every == 0 or it == c1.iterations:
                bar.set_postfix(loss=f"{rec['loss']:.4f}", n=rec["splats"])
                log.write({"stage": 1, "iteration": it, **rec, **_bin_stats(tr)})
            if cfg.eval_every and (it % cfg.eval_every == 0 or it == c1.iterations):
                p = held_out_psnr(lambda c: tr.render(c, pbr=False)["rgb"], data, cfg.eval_views)
                q = held_out_psnr(lambda c: tr.render(c)["pbr"], data, cfg.eval_views)
                rec_eval = {"stage": 1, "iteration": it, "psnr_test_rgb": p, "psnr_test_pbr": q}
                if tr.opacity_reset_at(it):
                    rec_eval["after_opacity_reset"] = True  # opacities just clamped: not representative
                log.write(rec_eval)
            if it % cfg.checkpoint_every == 0 or it == c1.iterations:
                result["checkpoint"] = save_checkpoint(
                    checkpoint_path(out, "stage1", it),
                    stage="stage1",
                    iteration=it,
                    config=cfgd,
                    scene=scene,
                    **tr.state_dict(),
                )
        bar.close()
        if c1.iterations == 0 or not os.path.exists(checkpoint_path(out, "stage1", c1.iterations)):
            result["checkpoint"] = save_checkpoint(
                checkpoint_path(out, "stage1", tr.iteration),
                stage="stage1",
                iteration=tr.iteration,
                config=cfgd,
                scene=scene,
                **tr.state_dict(),
            )
        tr.g.save_ply(os.path.join(out, "point_cloud.ply"))
        tr.env.envmap().save(os.path.join(out, "envmap_stage1.exr"))
        result["stage1_s"] = time.time() - t0
        result["stage1_peak_mb"] = _peak_mb(device)
        log.write(
            {
                "stage": 1,
                "done": True,
                "seconds": result["stage1_s"],
                "splats": tr.g.num,
                "peak_mb": result["stage1_peak_mb"],
                **_bin_stats(tr),
            }
        )

    if stages in ("all", "2"):
        c2 = cfg.stage2
        s1 = latest_checkpoint(out, "stage1")
        if s1 is None:
            raise FileNotFoundError(
                f"stage 2 needs a stage-1 checkpoint in {out} (stage1_*.pt); run stage 1 first"
            )
        t_init = time.time()
        ck1 = load_checkpoint(s1, stage="stage1")
        _check_scene(ck1, scene, cfg, s1)
        _check_lowpass(ck1, cfg, s1)
        g = Gaussians2D(**{k[2:]: v.to(device) for k, v in ck1["state"].items() if k.startswith("g.")})
        env1 = LearnedEnv(ck1["state"]["env.raw"].to(device))
        prev = latest_checkpoint(out, "stage2")
        if prev and not resume:
            raise FileExistsError(
                f"{out} already holds {os.path.basename(prev)}; pass --resume or use a new --out"
            )
        ck = None
        if prev:
            ck = load_checkpoint(prev, stage="stage2")
            _check_scene(ck, scene, cfg, prev)
            _check_resumable(ck, prev)
            _check_compat(ck, cfg, "stage2", prev)
        tr2 = Stage2Trainer(c2, data, g, env1, ck1["extent"], seed=cfg.seed)
        if ck is not None:
            tr2.load_state_dict(ck)
        _sync(device)
        result["stage2_init_s"] = time.time() - t_init
        log.write({"setup": "stage2", "seconds": result["stage2_init_s"]})
        _peak_mb(device, reset=True)
        t0 = time.time()
        bar = _progress(c2.iterations, tr2.iteration, "stage 2", quiet)
        from .common import render_gbuffer

        while tr2.iteration < c2.iterations:
            rec = tr2.step()
            it = tr2.iteration
            bar.update(1)
            if it % cfg.log_every == 0 or it % cfg.checkpoint_every == 0 or it == c2.iterations:
                rec = _host_record(rec, 2, it)
            if it % cfg.log_every == 0 or it == c2.iterations:
                bar.set_postfix(loss=f"{rec['loss']:.4f}")
                log.write({"stage": 2, "iteration": it, **rec, **_bin_stats(tr2)})
            if cfg.eval_every and (it % cfg.eval_every == 0 or it == c2.iterations):
                p = held_out_psnr(
                    lambda c: render_gbuffer(tr2.g, c, data.background).rgb, data, cfg.eval_views
                )
                log.write({"stage": 2, "iteration": it, "psnr_test_rgb": p})
            if it % cfg.checkpoint_every == 0 or it == c2.iterations:
                result["checkpoint"] = save_checkpoint(
                    checkpoint_path(out, "stage2", it),
                    stage="stage2",
                    iteration=it,
                    config=cfgd,
                    scene=scene,
                    **tr2.state_dict(),
                )
        bar.close()
        if not os.path.exists(checkpoint_path(out, "stage2", tr2.iteration)):
            result["checkpoint"] = save_checkpoint(
                checkpoint_path(out, "stage2", tr2.iteration),
                stage="stage2",
                iteration=tr2.iteration,
                config=cfgd,
                scene=scene,
                **tr2.state_dict(),
            )
        result.setdefault("checkpoint", checkpoint_path(out, "stage2", tr2.iteration))
        tr2.g.save_ply(os.path.join(out, "point_cloud_stage2.ply"))
        tr2.env.envmap().save(os.path.join(out, "envmap_stage2.exr"))
        result["stage2_s"] = time.time() - t0
        result["stage2_peak_mb"] = _peak_mb(device)
        log.write(
            {
                "stage": 2,
                "done": True,
                "seconds": result["stage2_s"],
                "peak_mb": result["stage2_peak_mb"],
                **_bin_stats(tr2),
            }
        )
    result["total_s"] = time.time() - t_start
    log.write({"total_seconds": result["total_s"]})
    return result


class TrainedModel:
    """A trained checkpoint: splats ``g``, learned env ``env`` (EnvMap), ``extent``, ``stage``,
    ``config`` (TrainConfig of the run)."""

    def __init__(self, g, env, extent, stage, config, path):
        self.g, self.env, self.extent, self.stage, self.config, self.path = (
            g,
            env,
            extent,
            stage,
            config,
            path,
        )


def load_trained(path: str, device: torch.device) -> TrainedModel:
    """Load a run folder (its latest stage-2, else stage-1 checkpoint) or a checkpoint file.

    Sets the rasterizer's default low-pass (``irgspp.raster.set_lowpass``) to the model's."""
    from ..config import drop_unknown, from_dict

    path = resolve_checkpoint(path)
    ck = load_checkpoint(path)
    if ck.get("stage") not in ("stage1", "stage2"):
        raise CheckpointError(f"{path}: unknown stage {ck.get('stage')!r}")
    st = ck.get("state", {})
    need = [f"g.{k}" for k in ("means", "quats", "log_scales", "opacity_logits", "sh")] + ["env.raw"]
    miss = [k for k in need if k not in st]
    if miss or "extent" not in ck:
        raise CheckpointError(
            f"{path}: checkpoint lacks {miss or ['extent']}; it was not written by train.py"
        )
    g = Gaussians2D(**{k[2:]: v.to(device) for k, v in st.items() if k.startswith("g.")})
    env = LearnedEnv(st["env.raw"].to(device)).envmap()
    stored, dropped = drop_unknown(TrainConfig, ck["config"])
    if dropped:
        # Options removed since the run: they no longer change anything this model is used for.
        warnings.warn(f"{path}: ignoring config key(s) this version does not know: {dropped}", stacklevel=2)
    cfg = from_dict(TrainConfig, {**stored, "lowpass": checkpoint_lowpass(ck)})
    # The splats render as they were trained: the rasterizer's default low-pass follows the model.
    set_lowpass(cfg.lowpass)
    return TrainedModel(g, env, float(ck["extent"]), ck["stage"], cfg, path)
