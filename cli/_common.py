"""Pieces shared by every command: option declarations, the pipeline builder, error mapping, staged output.

Options: the options every command that runs the pipeline takes (``--models``,
``--threads``, ``--variant``, ``--classical``, ``--int8``, ``--size``,
``--pnp-mask``, ``--rfm-evidence``) are declared once here. A command gets all
of them by decorating itself with :func:`pipeline_options` and taking one
``pipe: PipelineOptions`` argument; :meth:`PipelineOptions.build` is the one
place a command turns them into a pipeline, so ``infer``, ``eval`` and
``odometry`` accept the same options and build the same pipeline from them.

Errors: ``guarded`` turns any exception into one line on stderr and a
non-zero exit (2 for bad input, 1 for anything else). Set
``EFFISCENE_TRACEBACK=1`` to see the full traceback instead.

Output folders are written through ``staged_output``: files go to a hidden
sibling folder, which replaces/merges into the target only when the command
succeeds, so a failed run leaves nothing half-written behind.
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional, TypeVar

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from effiscene.errors import InputError, ModelError
from effiscene.sizes import parse_hw

__all__ = [
    "console",
    "err_console",
    "guarded",
    "staged_output",
    "make_progress",
    "write_json",
    "default_models_dir",
    "parse_size_option",
    "hw_param",
    "PipelineOptions",
    "pipeline_options",
    "CalibrationOptions",
    "calibration_options",
    "read_frames",
    "JsonOpt",
    "ModelsOpt",
    "ThreadsOpt",
    "VariantOpt",
    "ClassicalOpt",
    "Int8Opt",
    "SizeOpt",
    "PnpMaskOpt",
    "PnpRefineOpt",
    "RfmEvidenceOpt",
    "WideDepthOpt",
    "WorkersOpt",
    "OverwriteOpt",
    "run_resumable",
    "finish_run",
    "run_line",
]

console = Console()
err_console = Console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])

JsonOpt = Annotated[
    Optional[Path], typer.Option("--json", help="Also write the results as JSON to this file.")
]
ModelsOpt = Annotated[
    Optional[Path],
    typer.Option(
        "--models",
        help="Folder with the ONNX models (default: $EFFISCENE_MODELS or the bundled models/).",
    ),
]
ThreadsOpt = Annotated[int, typer.Option("--threads", min=1, help="CPU threads for inference.")]
VariantOpt = Annotated[
    str, typer.Option("--variant", help="Pose by 'pnp' (PnP from flow+depth) or 'dnn' (PoseNet).")
]
ClassicalOpt = Annotated[
    bool, typer.Option("--classical", help="OpenCV DIS flow + SGBM stereo instead of the networks (no models needed).")
]
Int8Opt = Annotated[bool, typer.Option("--int8", help="Use the *.int8.onnx models where they exist.")]
SizeOpt = Annotated[
    Optional[str],
    typer.Option("--size", help="Working size the networks run at, HxW (aspect ratio of the input kept, sides "
                 "rounded to the models' multiple; at least 32x32). Default: the working size the flow model "
                 "declares (its train_size if none; 192x624 for the bundled FastFlowCNN, 128x416 for the RAFT-small "
                 "of --flow-net raft), else 256x832; "
                 "256x832 with --classical."),
]
FlowNetOpt = Annotated[
    Optional[str],
    typer.Option("--flow-net", help="Run the models folder's flow_NAME.onnx instead of flow.onnx (the bundled "
                 "folder has 'fast': the CPU-shaped FastFlowCNN). Default: flow.onnx."),
]
DepthSizeOpt = Annotated[
    str,
    typer.Option("--depth-size", help="Working size of DepthCNN: 'model' (the train_size the depth model "
                 "declares, where it is most accurate), 'same' (the --size of the flow network) or HxW."),
]
PnpMaskOpt = Annotated[
    str, typer.Option("--pnp-mask", help="PnP point filter: photometric, fb (2nd flow pass) or none.")
]
PnpRefineOpt = Annotated[
    Optional[str], typer.Option("--pnp-refine", help="PnP points: stereo (Lucas-Kanade refinement of the flow "
                                "and the disparity at them), lk (the flow alone) or none. Default: stereo for the "
                                "networks, none for --classical.")
]
FlowRefineOpt = Annotated[
    Optional[str], typer.Option("--flow-refine", help="F^o: variational (the FlowCNN's flow refined densely by "
                                "OpenCV's variational energy, coarse to fine), dis (refined by OpenCV DIS's patch "
                                "search started from it, where the frame has texture, down to half the working size), "
                                "dis-fine (the same search down to the working size: more precise on real "
                                "photographs, 4-8 ms more a frame than dis on two cores) or none (as the network "
                                "gives it). Default: dis-fine for the networks, none for --classical.")
]
DepthRefineOpt = Annotated[
    Optional[str], typer.Option("--depth-refine", help="disparity: select (each pixel takes the better-matching "
                                "disparity of a neighbour one output cell away: sharper depth edges), match+select "
                                "(the same, with OpenCV's block matcher offering its matches as one more candidate), "
                                "match+select+full (and the selection once more at the input's size, the block matcher's "
                                "matches there among its candidates, then once more where it still matches badly, for "
                                "the written disparity and depth: sharper edges and thin structure on real photographs, "
                                "45-50 ms a frame more at 375x1242), match+select+tiles "
                                "(that only in the tiles where the written disparity matches badly: about as good on "
                                "the slanted real checks, less so on layered scenes, at under half the cost), "
                                "variational (refined densely by the same energy on the stereo pair; about 10 ms a "
                                "frame more), select+variational, or none. Default: match+select for the networks, "
                                "none for --classical.")
]
WideDepthOpt = Annotated[
    Optional[bool],
    typer.Option("--wide-depth/--no-wide-depth", help="In a close scene (over 5% of DepthCNN's disparities above "
                 "40 px at 416 wide) run it again at half its size and fuse the two disparities by their match "
                 "cost. Default: on for the networks, off for --classical."),
]
RfmEvidenceOpt = Annotated[
    Optional[bool],
    typer.Option("--rfm-evidence/--no-rfm-evidence", help="RfM motion-evidence rule on / off (paper's layer); "
                 "default: as the rfm_boundary model declares (always on for --classical)."),
]
WorkersOpt = Annotated[
    int,
    typer.Option("--workers", min=1, help="Run frames in N processes; --threads is split between them "
                 "(threads // N each, at least 1). Outputs do not depend on N."),
]
OverwriteOpt = Annotated[
    bool,
    typer.Option("--overwrite", help="Start afresh: remove what an earlier run wrote into OUT. Default: "
                 "resume it (frames whose outputs are complete and valid are skipped)."),
]


def default_models_dir() -> Path:
    """The models folder used when ``--models`` is not given (:func:`effiscene.runtime.models.default_models_dir`)."""
    from effiscene.runtime.models import default_models_dir as models_dir  # not at import: --help stays fast

    return models_dir()


def parse_size_option(text: str | None, option: str = "--size") -> tuple[int, int] | None:
    """An ``HxW`` option value → ``(H, W)``; ``None`` stays ``None``.

    Raises:
        InputError: not ``HxW`` with positive sides (one line naming ``option``; exit 2).
    """
    if text is None:
        return None
    try:
        return parse_hw(text, option)
    except ValueError as exc:
        raise InputError(None, str(exc)) from None


def hw_param(text: str, option: str) -> tuple[int, int]:
    """Like :func:`parse_size_option` for a required value, as a ``typer.BadParameter`` (usage error)."""
    try:
        return parse_hw(text, option)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=option) from None


@dataclass(frozen=True)
class PipelineOptions:
    """The pipeline options of a command (see :func:`pipeline_options`), checked."""

    models: Optional[Path] = None
    threads: Optional[int] = None
    variant: str = "pnp"
    classical: bool = False
    int8: bool = False
    size: Optional[tuple[int, int]] = None
    pnp_mask: str = "photometric"
    evidence: Optional[bool] = None
    depth_size: Any = "model"
    flow_net: Optional[str] = None
    pnp_refine: Optional[str] = None
    flow_refine: Optional[str] = None
    depth_refine: Optional[str] = None
    wide_depth: Optional[bool] = None

    @classmethod
    def from_cli(cls, models: Optional[Path] = None, threads: Optional[int] = None, variant: str = "pnp",
                 classical: bool = False, int8: bool = False, size: Optional[str] = None,
                 pnp_mask: str = "photometric", rfm_evidence: Optional[bool] = None,
                 depth_size: str = "model", flow_net: Optional[str] = None,
                 pnp_refine: Optional[str] = None, flow_refine: Optional[str] = None,
                 depth_refine: Optional[str] = None, wide_depth: Optional[bool] = None) -> "PipelineOptions":
        """Check the raw option values.

        Raises:
            InputError: a bad ``--variant``, ``--pnp-mask``, ``--pnp-refine``, ``--flow-refine``,
                ``--depth-refine``, ``--size`` or ``--flow-net``, or
                ``--classical`` with ``--variant dnn`` or ``--flow-net``.
        """
        from effiscene.runtime.checks import MIN_SIDE
        from effiscene.runtime.models import FLOW_NET_RE
        from effiscene.runtime.pipeline import DEPTH_REFINES, FLOW_REFINES, PNP_MASKS, PNP_REFINES, VARIANTS

        if variant not in VARIANTS:
            raise InputError(None, f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
        if classical and variant == "dnn":
            raise InputError(None, "--classical has no pose network: use --variant pnp")
        if flow_net is not None and not FLOW_NET_RE.fullmatch(flow_net):
            raise InputError(None, f"--flow-net takes a name of lower-case letters, digits and '-' "
                             f"(flow_NAME.onnx), got {flow_net!r}")
        if classical and flow_net is not None:
            raise InputError(None, "--classical runs no flow network: drop --flow-net")
        if pnp_mask not in PNP_MASKS:
            raise InputError(None, f"--pnp-mask must be one of {', '.join(PNP_MASKS)}, got {pnp_mask!r}")
        if pnp_refine is not None and pnp_refine not in PNP_REFINES:
            raise InputError(None, f"--pnp-refine must be one of {', '.join(PNP_REFINES)}, got {pnp_refine!r}")
        hw = parse_size_option(size)
        if hw is not None and min(hw) < MIN_SIDE:
            raise InputError(None, f"--size sides must be at least {MIN_SIDE} px (the networks downsample by "
                             f"{MIN_SIDE}), got {size!r}")
        dsize: Any = depth_size if depth_size in ("model", "same") else parse_size_option(depth_size, "--depth-size")
        if isinstance(dsize, tuple) and min(dsize) < MIN_SIDE:
            raise InputError(None, f"--depth-size sides must be at least {MIN_SIDE} px, got {depth_size!r}")
        if flow_refine is not None and flow_refine not in FLOW_REFINES:
            raise InputError(None, f"--flow-refine must be one of {', '.join(FLOW_REFINES)}, got {flow_refine!r}")
        if depth_refine is not None and depth_refine not in DEPTH_REFINES:
            raise InputError(None, f"--depth-refine must be one of {', '.join(DEPTH_REFINES)}, got {depth_refine!r}")
        return cls(models, threads, variant, classical, int8, hw, pnp_mask, rfm_evidence, dsize, flow_net, pnp_refine,
                   flow_refine, depth_refine, wide_depth)

    def build(self, hint: str = "") -> Any:
        """The ONNX pipeline from the models folder, or the OpenCV classical one with ``--classical``.

        ``hint`` is added to the error for a missing models folder (e.g. another way out
        that only this command offers).

        Raises:
            ModelError: no models folder, or a model in it is missing or invalid.
        """
        refine = {} if self.pnp_refine is None else {"pnp_refine": self.pnp_refine}
        for key in ("flow_refine", "depth_refine", "wide_depth"):
            if getattr(self, key) is not None:
                refine[key] = getattr(self, key)
        if self.classical:
            from effiscene.runtime import ClassicalPipeline

            return ClassicalPipeline(threads=self.threads, models_dir=self.models, working_size=self.size,
                                     pnp_mask=self.pnp_mask, evidence=self.evidence, **refine)
        models = Path(self.models) if self.models is not None else default_models_dir()
        if not models.is_dir():
            raise ModelError(models, "no such models folder (export models with `effiscene export --ckpt CKPT "
                             f"-o DIR`, pass --models DIR, set EFFISCENE_MODELS, or use --classical{hint})")
        from effiscene.runtime import Pipeline

        return Pipeline.from_dir(models, threads=self.threads, variant=self.variant, working_size=self.size,
                                 int8=self.int8, pnp_mask=self.pnp_mask, evidence=self.evidence,
                                 depth_working_size=self.depth_size, flow_net=self.flow_net, **refine)


#: The parameters :func:`pipeline_options` adds: (name, annotation, default), in --help order.
_PIPELINE_PARAMS = (
    ("models", ModelsOpt, None),
    ("threads", ThreadsOpt, None),  # None: $EFFISCENE_THREADS or 2
    ("variant", VariantOpt, "pnp"),
    ("classical", ClassicalOpt, False),
    ("int8", Int8Opt, False),
    ("size", SizeOpt, None),
    ("pnp_mask", PnpMaskOpt, "photometric"),
    ("pnp_refine", PnpRefineOpt, None),
    ("flow_refine", FlowRefineOpt, None),
    ("depth_refine", DepthRefineOpt, None),
    ("wide_depth", WideDepthOpt, None),
    ("rfm_evidence", RfmEvidenceOpt, None),
    ("depth_size", DepthSizeOpt, "model"),
    ("flow_net", FlowNetOpt, None),
)


def _inject(fn: F, name: str, table: tuple, build: Callable[..., Any]) -> F:
    """``fn`` with its parameter ``name`` replaced on the command line by the options of ``table``
    (``(name, annotation, default)`` each); the command receives ``build(**their values)`` as ``name``."""
    sig = inspect.signature(fn, eval_str=True)
    if name not in sig.parameters:
        raise TypeError(f"{fn.__name__} must take a {name!r} parameter")
    names = [n for n, _, _ in table]
    extra = [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=d, annotation=a) for n, a, d in table]
    params: list[inspect.Parameter] = []
    after = False  # parameters after the inserted ones must be keyword-only too
    for p in sig.parameters.values():
        if p.name == name:
            params += extra
            after = True
        elif after and p.kind is p.POSITIONAL_OR_KEYWORD:
            params.append(p.replace(kind=p.KEYWORD_ONLY))
        else:
            params.append(p)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        raw = {n: kwargs.pop(n) for n in names if n in kwargs}
        return fn(*args, **{name: build(**raw)}, **kwargs)

    wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {**{p.name: p.annotation for p in params}, "return": sig.return_annotation}
    return wrapper  # type: ignore[return-value]


def pipeline_options(fn: F) -> F:
    """Give a command the pipeline options in place of its ``pipe`` parameter.

    The decorated command declares ``pipe: PipelineOptions``; its command line
    shows ``--models --threads --variant --classical --int8 --size --pnp-mask
    --pnp-refine --flow-refine --depth-refine --wide-depth --rfm-evidence --depth-size --flow-net`` there instead, and the command receives them checked
    (:meth:`PipelineOptions.from_cli`) as ``pipe``. Put :func:`guarded` above it
    so that a bad value is a one-line error.
    """
    return _inject(fn, "pipe", _PIPELINE_PARAMS, PipelineOptions.from_cli)


_CALIB_FLAGS = ("fx", "fy", "cx", "cy", "baseline")


def read_frames(left_t: Path, left_t1: Path, right_t: Path):
    """The three images of one stereo frame pair, read and checked (``infer``, ``bench --frames``).

    Raises:
        InputError: a file that cannot be read as an image, one too small, or sizes that differ
            (the error names the file).
    """
    from effiscene.io import read_image
    from effiscene.runtime.checks import check_image_size

    imgs = [read_image(p) for p in (left_t, left_t1, right_t)]
    H, W = imgs[0].shape[:2]
    check_image_size((H, W), left_t)
    for p, a in zip((left_t1, right_t), imgs[1:]):
        h, w = a.shape[:2]
        if (h, w) != (H, W):
            raise InputError(p, f"is {w}x{h} but {left_t.name} is {W}x{H} (the three images must have one size)")
    return imgs


#: The calibration of one frame pair (``infer``, ``bench --frames``): a KITTI file or the five flags.
CalibOpt = Annotated[
    Optional[Path],
    typer.Option("--calib", help="KITTI calibration (calib_cam_to_cam.txt, KITTI 2012 or odometry calib.txt)."),
]
_CALIB_PARAMS = (  # what calibration_options adds, in --help order
    ("calib", CalibOpt, None),
    ("fx", Annotated[Optional[float], typer.Option("--fx", help="Focal length x (px) at the input resolution.")], None),
    ("fy", Annotated[Optional[float], typer.Option("--fy", help="Focal length y (px).")], None),
    ("cx", Annotated[Optional[float], typer.Option("--cx", help="Principal point x (px).")], None),
    ("cy", Annotated[Optional[float], typer.Option("--cy", help="Principal point y (px).")], None),
    ("baseline", Annotated[Optional[float], typer.Option("--baseline", help="Stereo baseline (m).")], None),
)


@dataclass(frozen=True)
class CalibrationOptions:
    """``--calib FILE`` or ``--fx --fy --cx --cy --baseline``, as given (:func:`calibration_options`)."""

    calib: Optional[Path] = None
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    baseline: Optional[float] = None

    def given(self) -> bool:
        """Whether any of them was given."""
        return self.calib is not None or any(getattr(self, k) is not None for k in _CALIB_FLAGS)

    def resolve(self) -> tuple[Any, float]:
        """K ``(3, 3)`` and the baseline (metres) from ``--calib FILE`` or the five flags.

        Raises:
            InputError: neither given, both given, some flags missing, a NaN / inf, or a non-positive value.
        """
        import numpy as np

        from effiscene.runtime.checks import check_finite_flags

        flags = {k: getattr(self, k) for k in _CALIB_FLAGS}
        check_finite_flags(**flags)
        given = [k for k, v in flags.items() if v is not None]
        if self.calib is not None:
            if given:
                raise InputError(
                    None, f"give either --calib or the flags, not both (got --calib and --{', --'.join(given)})"
                )
            from effiscene.io import read_calib

            c = read_calib(self.calib)
            return np.array(c.K, dtype=np.float64), float(c.baseline)
        if not given:
            raise InputError(
                None, "missing calibration: give --calib FILE (KITTI calib) or --fx --fy --cx --cy --baseline"
            )
        missing = [k for k in _CALIB_FLAGS if flags[k] is None]
        if missing:
            raise InputError(
                None, f"incomplete calibration: missing --{', --'.join(missing)} (or give --calib FILE)"
            )
        for k in ("fx", "fy", "baseline"):
            if not flags[k] > 0:  # type: ignore[operator]
                raise InputError(None, f"--{k} must be positive, got {flags[k]}")
        K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)
        return K, float(self.baseline)  # type: ignore[arg-type]

    def check(self, K: Any, baseline: float, hw: tuple[int, int]) -> None:
        """Refuse a calibration that cannot belong to ``H × W`` images (``effiscene.runtime.checks``),
        the error naming the file or the flags."""
        from effiscene.runtime.checks import check_calibration

        check_calibration(K, baseline, hw, self.calib if self.calib is not None else "--fx/--fy/--cx/--cy/--baseline")


def calibration_options(fn: F) -> F:
    """Give a command ``--calib --fx --fy --cx --cy --baseline`` in place of its
    ``cal: CalibrationOptions`` parameter, as :func:`pipeline_options` gives ``pipe``."""
    return _inject(fn, "cal", _CALIB_PARAMS, CalibrationOptions)


def guarded(fn: F) -> F:
    """Decorate a command so that errors become one line and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.BadParameter, KeyboardInterrupt):
            raise
        except Exception as exc:  # noqa: BLE001 - the CLI boundary
            if os.environ.get("EFFISCENE_TRACEBACK"):
                raise
            code = 2 if isinstance(exc, (InputError, FileNotFoundError)) else 1
            if isinstance(exc, FileNotFoundError) and exc.filename:
                msg = f"{exc.filename}: no such file or directory"
            else:
                msg = str(exc) or type(exc).__name__
            err_console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
            raise typer.Exit(code) from None

    return wrapper  # type: ignore[return-value]


@contextmanager
def staged_output(out: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success its files land in ``out``.

    On any exception the temporary folder is removed and ``out`` is left as it
    was (not created if it did not exist).
    """
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    # mkdtemp makes a 0700 folder; give it the permissions a plain mkdir would.
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not out.exists():
        tmp.rename(out)
        return
    if not out.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(out, "exists and is not a directory")
    for entry in sorted(tmp.rglob("*")):
        rel = entry.relative_to(tmp)
        dest = out / rel
        if entry.is_dir():
            dest.mkdir(parents=True, exist_ok=True)
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(entry, dest)
    shutil.rmtree(tmp, ignore_errors=True)


def make_progress(transient: bool = False) -> Progress:
    """The progress bar every long command uses (stderr, so --json stays clean)."""
    return Progress(
        SpinnerColumn(),
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=err_console,
        transient=transient,
    )


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically (``effiscene.io.atomic_write_text``)."""
    from effiscene.io import atomic_write_text

    atomic_write_text(Path(path), json.dumps(obj, indent=2, sort_keys=False) + "\n")


def run_resumable(task: Any, pipe: PipelineOptions, pipeline: Any, workers: int = 1, overwrite: bool = False,
                  description: str = "frames") -> tuple[Any, str]:
    """Run a dataset task resumably into ``task.out`` (:mod:`effiscene.runtime.runner`).

    Records (or checks) ``OUT/run.json``, runs the frames not yet done in
    ``workers`` processes under one progress bar, printing each failed frame as
    one line. Returns ``(RunSummary, state)``, state ``"new"``, ``"resume"`` or
    ``"overwrite"``; :func:`finish_run` turns the summary into the exit code.

    Raises:
        InputError: OUT records another run (exit 2, nothing written).
    """
    import dataclasses

    from effiscene.runtime.runner import prepare_out, run_dataset, run_record, split_threads
    from effiscene.runtime.session import resolve_threads

    state = prepare_out(task.out, run_record(task.layout, task.dataset, pipeline), task.owned, overwrite)
    per = split_threads(resolve_threads(pipe.threads), workers)
    factory = dataclasses.replace(pipe, threads=per).build

    def on_failure(name: str, error: str) -> None:
        err_console.print(f"[bold red]failed:[/] frame {name}: {error}", highlight=False, soft_wrap=True)

    def on_stop() -> None:
        err_console.print("[yellow]interrupted:[/] finishing the frame(s) in flight (Ctrl-C again to abort)",
                          highlight=False)

    try:
        with make_progress() as progress:
            summary = run_dataset(task, pipeline, factory=factory, workers=workers,
                                  progress=progress, description=description, on_failure=on_failure,
                                  on_stop=on_stop)
    except KeyboardInterrupt:  # the second Ctrl-C: aborted mid-frame, still consistent (no record, redone)
        err_console.print("[yellow]aborted:[/] the frame in flight will be redone; rerun the same command to resume",
                          highlight=False)
        raise typer.Exit(130) from None
    return summary, state


def run_line(summary: Any, out: Path, what: str = "frames") -> str:
    """One line: ``"12 frames → OUT: 8 computed, 4 already done, 1 failed (3.1 frames/s)"``."""
    parts = [f"{len(summary.computed)} computed"]
    if summary.resumed:
        parts.append(f"{len(summary.resumed)} already done")
    if summary.failed:
        parts.append(f"{len(summary.failed)} failed")
    msg = f"{len(summary.names)} {what} → {out}: {', '.join(parts)}"
    if summary.frames_per_s is not None:
        msg += f" ({summary.frames_per_s:.2f} {what}/s, {summary.workers} worker{'s' * (summary.workers > 1)})"
    return msg


def finish_run(summary: Any, what: str = "frames") -> None:
    """Exit 130 if the run was interrupted, 1 if a frame failed (naming them), else return."""
    if summary.interrupted:
        left = len(summary.names) - len(summary.computed) - len(summary.resumed) - len(summary.failed)
        err_console.print(f"[yellow]interrupted:[/] {left} {what} not started; rerun the same command to resume",
                          highlight=False)
        raise typer.Exit(summary.exit_code)
    if summary.failed:
        names = ", ".join(n for n, _ in summary.failed)
        err_console.print(f"[bold red]error:[/] {len(summary.failed)} of {len(summary.names)} {what} failed: {names}",
                          highlight=False, soft_wrap=True)
        raise typer.Exit(summary.exit_code)
