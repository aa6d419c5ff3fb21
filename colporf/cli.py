"""Command line: ``colporf refine``, ``evaluate``, ``mesh`` and ``export``. Options -> config -> library call."""

from __future__ import annotations

import json
import logging
import sys
import traceback
from pathlib import Path

import click

from . import ColporfError, __version__, logger
from .config import apply_overrides, confs
from .rundir import Interrupted

PathArg = click.Path(path_type=Path)


def quiet_half_built_objects() -> None:
    """A stop can land inside any constructor (a progress bar's, say); the half-built object's
    destructor then fails on the way out, and Python prints that as a traceback after the one line
    that matters. On the way out of a stop, such failures go to the debug log instead."""
    def hook(unraisable: "sys.UnraisableHookArgs") -> None:
        logger.debug("after the stop, %s: %r", unraisable.err_msg or "ignored", unraisable.exc_value)
    sys.unraisablehook = hook


def run_guarded(fn, verbose: bool) -> None:
    """One clear line and a non-zero exit for every failure; a traceback only with --verbose."""
    try:
        fn()
    except ColporfError as e:
        click.echo(f"colporf: error: {e}", err=True)
        sys.exit(1)
    except Interrupted as e:
        quiet_half_built_objects()
        click.echo(f"colporf: interrupted by {e}; {e.kept}", err=True)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        quiet_half_built_objects()
        click.echo("colporf: interrupted; nothing was written", err=True)
        sys.exit(130)
    except Exception as e:  # a bug, not bad input: still one line unless asked for more
        if verbose:
            traceback.print_exc()
        click.echo(f"colporf: internal error: {type(e).__name__}: {e} (rerun with --verbose for details)", err=True)
        sys.exit(2)


def run() -> None:
    """The console entry point: ``main``, with click's own usage errors (an unknown option, a bad
    choice) as one ``colporf: error:`` line too, instead of a usage block."""
    try:
        code = main.main(standalone_mode=False)
    except click.exceptions.NoArgsIsHelpError as e:  # plain ``colporf``: the help, as usual
        click.echo(e.ctx.get_help(), err=True)
        sys.exit(e.exit_code)
    except click.ClickException as e:
        hint = f" (see {e.ctx.command_path} --help)" if getattr(e, "ctx", None) is not None else ""
        click.echo(f"colporf: error: {e.format_message()}{hint}", err=True)
        sys.exit(e.exit_code)
    except click.exceptions.Abort:  # Ctrl-C while click itself was reading input
        click.echo("colporf: interrupted; nothing was written", err=True)
        sys.exit(130)
    sys.exit(code or 0)


def setup_logging(quiet: bool, verbose: bool) -> None:
    level = logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("[colporf] %(message)s"))
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    import pycolmap  # COLMAP's own (glog) chatter: errors only, unless --verbose

    pycolmap.logging.minloglevel = pycolmap.logging.INFO if verbose else pycolmap.logging.ERROR


@click.group()
@click.version_option(__version__)
def main() -> None:
    """Refine COLMAP camera poses with PoRF (ICLR 2024)."""


@main.command()
@click.argument("sparse_dir", type=PathArg)
@click.argument("images_dir", type=PathArg)
@click.option("-o", "--output", "out_dir", type=PathArg, required=True, help="Folder for the refined model.")
@click.option("--database", type=PathArg, help="COLMAP database (default: ../../database.db or ../database.db).")
@click.option("--preset", type=click.Choice(list(confs)), default="default", show_default=True,
              help="'paper' uses the NeuS MLP field of the paper (slow; for comparisons).")
@click.option("--iters", type=click.IntRange(min=0),
              help="Joint-optimisation iterations (default: 5000 on CUDA; on CPU 0 after the feature stage, where"
                   " it was measured not to pay, 500 without one; 0 skips it).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--pose-model", type=click.Choice(["porf", "per-frame"]), default="porf", show_default=True)
@click.option("--refine-intrinsics", type=click.Choice(["none", "focal-pp", "all"]), default="all",
              show_default=True, help="Which camera parameters are refined with the poses.")
@click.option("--refine-rigs", is_flag=True,
              help="Multi-camera rigs: the bundle adjustment also refines each non-reference sensor's"
                   " sensor_from_rig (sensors seen in enough frames; default: kept as given).")
@click.option("--no-epipolar", is_flag=True, help="Drop the epipolar loss (rendering only).")
@click.option("--no-feature-stage", is_flag=True,
              help="Skip the denser SIFT + bundle adjustment before the joint optimisation (the paper's pipeline).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--scheduler", metavar="ADDRESS", default="",
              help="Run SIFT, matching and keypoint adjustment on the workers of this Dask scheduler (e.g."
                   " tcp://10.0.0.5:8786; needs colporf[cluster]; the output is the same). Default: in this process.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Any setting, e.g. --set render.rays=1024 --set loss.threshold=10.")
@click.option("--overwrite", is_flag=True, help="Replace OUT_DIR if it exists (only once the new one is complete).")
@click.option("--resume", is_flag=True,
              help="Continue a run of OUT_DIR that was stopped (Ctrl-C, SIGTERM, a crash) with the same inputs and settings.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar, warnings only.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging and tracebacks.")
def refine(sparse_dir: Path, images_dir: Path, out_dir: Path, database: Path | None, preset: str,
           iters: int | None, device: str, pose_model: str, refine_intrinsics: str, refine_rigs: bool,
           no_epipolar: bool, no_feature_stage: bool, seed: int, scheduler: str,
           overrides: tuple[str, ...], overwrite: bool, resume: bool, quiet: bool, verbose: bool) -> None:
    """Refine the model in SPARSE_DIR (images in IMAGES_DIR) into OUT_DIR."""
    setup_logging(quiet, verbose)

    def job() -> None:
        conf = confs[preset]()
        conf.device, conf.seed, conf.scheduler = device, seed, scheduler
        conf.pose.model = pose_model
        conf.intrinsics.mode = refine_intrinsics
        conf.features.refine_rigs = refine_rigs
        if iters is not None:
            conf.iters = iters
        if no_epipolar:
            conf.loss.epipolar = 0.0
        if no_feature_stage:
            conf.features.densify = conf.features.bundle_adjust = False
        apply_overrides(conf, list(overrides))
        from .refine import main as refine_main  # torch (2-3 s) only once the settings are fine

        refine_main(conf, sparse_dir, images_dir, out_dir, database=database, overwrite=overwrite,
                    show_progress=not quiet, resume=resume)
        line = json.loads((out_dir / "report.json").read_text())["summary"]["line"]
        click.echo(f"colporf: {line}\ncolporf: refined model written to {out_dir} (report: {out_dir / 'report.json'})")

    run_guarded(job, verbose)


@main.command()
@click.argument("model", type=PathArg)
@click.argument("reference", type=PathArg)
@click.option("--json", "as_json", is_flag=True, help="Print the full result as JSON.")
def evaluate(model: Path, reference: Path, as_json: bool) -> None:
    """Pose errors of MODEL against REFERENCE after Sim(3) alignment on camera centres."""

    def job() -> None:
        from .evaluate import evaluate_paths

        res = evaluate_paths(model, reference)
        if as_json:
            click.echo(json.dumps(res, indent=1))
            return
        for row in res["per_image"]:
            click.echo(f"{row['name']:>30s}  rot {row['rotation_deg']:8.4f} deg  centre {row['centre']:.6g}")
        r, c = res["rotation_deg"], res["centre"]
        click.echo(f"rotation shared by every camera {res['common_rotation_deg']:.4f} deg; without it, rotation mean "
                   f"{res['rotation_deg_without_common']['mean']:.4f} deg")
        click.echo(f"{res['num_images']} images: rotation mean {r['mean']:.4f} / median {r['median']:.4f} deg, "
                   f"centre mean {c['mean']:.6g} / median {c['median']:.6g}")

    run_guarded(job, verbose=False)


@main.command()
@click.argument("out_dir", type=PathArg)
@click.option("--resolution", type=click.IntRange(min=16, max=1024), default=256, show_default=True,
              help="Grid points per axis over the unit sphere's cube (memory and time grow with its cube).")
@click.option("-q", "--quiet", is_flag=True, help="Warnings only.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging and tracebacks.")
def mesh(out_dir: Path, resolution: int, quiet: bool, verbose: bool) -> None:
    """Extract the surface of a refine's field (OUT_DIR/field.pt) as OUT_DIR/mesh.ply + mesh.png."""
    setup_logging(quiet, verbose)

    def job() -> None:
        from .porf.mesh import write_mesh  # torch/open3d import only once the arguments are fine

        res = write_mesh(out_dir, resolution)
        click.echo(f"colporf: mesh written to {res.ply} ({res.vertices} vertices, {res.triangles} triangles; "
                   f"preview: {res.png}) in {res.seconds:.1f} s")

    run_guarded(job, verbose)


@main.command()
@click.argument("model", type=PathArg)
@click.argument("images_dir", type=PathArg)
@click.option("-o", "--output", "out_dir", type=PathArg, required=True, help="Folder for the exported files.")
@click.option("--format", "fmt", type=click.Choice(["neus", "nerfstudio", "instant-ngp"]), required=True,
              help="neus: cameras_sphere.npz + undistorted images; nerfstudio / instant-ngp: transforms.json.")
@click.option("--undistort", is_flag=True,
              help="Write each photo resampled into its camera without the distortion, with masks (always for neus).")
@click.option("--overwrite", is_flag=True, help="Replace OUT_DIR if it exists (only once the new one is complete).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar, warnings only.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging and tracebacks.")
def export(model: Path, images_dir: Path, out_dir: Path, fmt: str, undistort: bool, overwrite: bool, quiet: bool,
           verbose: bool) -> None:
    """Write the cameras of MODEL (a refined output or any COLMAP model; images in IMAGES_DIR) for
    NeuS-family tools, nerfstudio or instant-ngp."""
    setup_logging(quiet, verbose)

    def job() -> None:
        from .export import export as export_model

        res = export_model(model, images_dir, out_dir, fmt, undistort, overwrite, show_progress=not quiet)
        click.echo(f"colporf: {res.images} images exported for {res.fmt} to {res.out_dir}"
                   f"{' (undistorted)' if res.undistorted else ''}")

    run_guarded(job, verbose)
