"""The optimisation loop: optimisers and schedules per parameter group, progress, NaN guard,
checkpoints and clean stops."""

from __future__ import annotations

import math
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from .. import ColporfError, logger
from ..config import RefineConfig
from ..geometry import rotation_angle_deg
from ..profiling import step
from ..rundir import Interrupted, StopSignals, torch_save
from .model import PoRFModel


@dataclass
class TrainResult:
    """What training produced: refined normalised poses and intrinsics, and its history."""

    R: np.ndarray  # [N x 3 x 3] camera-to-world, normalised frame
    C: np.ndarray  # [N x 3]
    focal: np.ndarray  # [num cameras x 2]
    pp: np.ndarray  # [num cameras x 2]
    dist_delta: list[np.ndarray]  # per camera, change of the distortion parameters
    history: list[dict[str, float]] = field(default_factory=list)
    seconds: float = 0.0


def cosine(progress: float, floor: float = 0.05) -> float:
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))


def lr_factor(group: str, it: int, conf: RefineConfig) -> float:
    """Field: linear warm-up, then cosine to 0.05x (NeuS). Pose: cosine to 0.05x, which the
    paper's constant rate does not need over 50k iterations but a short run does, to stop
    Adam's jitter at the end. Pose and intrinsics: zero until their ``start``, then cosine."""
    progress = it / max(conf.iters - 1, 1)
    if group == "field":
        if it < conf.warmup:
            return (it + 1) / conf.warmup
        return cosine((it - conf.warmup) / max(conf.iters - conf.warmup, 1))
    start = conf.intrinsics.start if group == "intrinsics" else conf.pose.start
    return 0.0 if progress < start else cosine((progress - start) / max(1 - start, 1e-9))


def _save(path: Path, it: int, model: PoRFModel, opt: torch.optim.Optimizer, gen: torch.Generator,
          history: list[dict[str, float]], sums: list[Tensor], seconds: float) -> None:
    """Everything the loop carries from one iteration to the next, so a resumed run continues
    exactly (same random draws, same Adam moments, same running average)."""
    state = {"iteration": it, "model": model.state_dict(), "optim": opt.state_dict(), "generator": gen.get_state(),
             "history": history, "sums": sums, "seconds": seconds}
    torch_save(state, path)


@step("training")
def train(model: PoRFModel, conf: RefineConfig, show_progress: bool = True, checkpoint: Path | None = None,
          stop: StopSignals | None = None) -> TrainResult:
    """Run ``conf.iters`` iterations; raise ColporfError on a non-finite loss (nothing is written).

    With ``checkpoint``, the loop starts from the state saved there (if any) and saves its state
    every ``conf.checkpoint_every`` seconds, after the last iteration and when ``stop`` reports a
    signal, which it then raises (:class:`Interrupted`) between two iterations."""
    dev = model.scene.rgb.device
    gen = torch.Generator(device=dev)
    gen.manual_seed(conf.seed)
    lrs = {"field": conf.field.lr, "pose": conf.pose.lr, "intrinsics": conf.intrinsics.lr}
    groups = model.param_groups()
    # the fused kernel: one pass over the dense grid's 9.5 M parameters (2 CPU cores: 28 ms a step, 154 ms
    # with foreach; the same updates to 5e-10)
    opt = torch.optim.Adam([{"params": p, "lr": lrs[g], "name": g} for g, p in groups.items()], eps=1e-15,
                           fused=True)
    R0 = model.scene.R0.detach().cpu().numpy()
    C0 = model.scene.C0.detach().cpu().numpy()
    history: list[dict[str, float]] = []
    avg_from = conf.iters - max(round(conf.pose.average * conf.iters), 1)  # last iterate when average = 0
    sums: list[Tensor] = []
    first, done_seconds = 0, 0.0
    if checkpoint is not None and checkpoint.is_file():
        try:
            state = torch.load(checkpoint, map_location=dev, weights_only=True)
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optim"])
            gen.set_state(state["generator"].cpu())  # a CPU byte tensor, whatever the generator's device
        except Exception as e:
            raise ColporfError(f"cannot read the checkpoint {checkpoint} ({type(e).__name__}); rerun without"
                               " --resume") from None
        first, history, sums, done_seconds = state["iteration"], state["history"], state["sums"], state["seconds"]
        logger.info("joint optimisation: resuming at iteration %d of %d", first, conf.iters)
    start = time.perf_counter() - done_seconds
    saved = time.monotonic()
    bar = tqdm(range(first, conf.iters), desc="refine", disable=not show_progress, dynamic_ncols=True,
               mininterval=0.5, initial=first, total=conf.iters)
    with stop.deferred() if stop is not None else nullcontext():
        for it in bar:
            model.field.set_progress(it / max(conf.iters - 1, 1))
            for g in opt.param_groups:
                g["lr"] = lrs[g["name"]] * lr_factor(g["name"], it, conf)
            terms = model(gen)
            if not torch.isfinite(terms["total"]):
                bad = [k for k, v in terms.items() if not torch.isfinite(v)]
                raise ColporfError(f"training diverged: non-finite loss ({', '.join(bad)}) at iteration {it}")
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            opt.step()
            if it >= avg_from:
                with torch.no_grad():
                    now = [model.pose.residual(), *model.intrinsics()]
                    sums = now if not sums else [a + b for a, b in zip(sums, now)]
            if it % conf.log_every == 0 or it == conf.iters - 1:
                with torch.no_grad():
                    R, C = (t.cpu().numpy() for t in model.camera_poses())
                rec = {k: float(v.detach()) for k, v in terms.items()}
                rec.update(iteration=it, seconds=time.perf_counter() - start,
                           inv_s=float(model.field.inv_s().detach()),
                           mean_rotation_update_deg=float(rotation_angle_deg(R0, R).mean()),
                           mean_centre_update=float(np.linalg.norm(C - C0, axis=1).mean()))
                history.append(rec)
                bar.set_postfix(colour=f"{rec['colour']:.4f}", epi=f"{rec['epipolar']:.2f}",
                                inl=f"{rec['inlier_rate']:.2f}", drot=f"{rec['mean_rotation_update_deg']:.3f}deg")
            signum = stop.requested() if stop is not None else None
            if checkpoint is not None and (signum or it == conf.iters - 1
                                           or time.monotonic() - saved >= conf.checkpoint_every):
                _save(checkpoint, it + 1, model, opt, gen, history, sums, time.perf_counter() - start)
                saved = time.monotonic()
                logger.debug("checkpoint: iteration %d saved", it + 1)
            if signum:
                bar.close()
                raise Interrupted(signum)
    bar.close()
    with torch.no_grad():
        d, f, c, dk = (v / (conf.iters - avg_from) for v in sums)
        R, C = model.camera_poses(d)
    return TrainResult(
        R=R.double().cpu().numpy(), C=C.double().cpu().numpy(),
        focal=f.double().cpu().numpy(), pp=c.double().cpu().numpy(),
        dist_delta=[k.double().cpu().numpy() for k in dk],
        history=history, seconds=time.perf_counter() - start,
    )
