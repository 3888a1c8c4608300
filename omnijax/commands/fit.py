"""``omnijax fit``: identify a robot's parameters from MCAP logs, print the estimates, write a report.

Usage::

    omnijax fit                                  # the sample: data/omni3.mcap with fitting/omni3.toml
    omnijax fit run.mcap --spec robot.toml       # your log and spec
    omnijax fit run.mcap                         # spec found beside the log or in fitting/ (see below)
    omnijax fit a.mcap b.mcap --out results/     # fitted together, reports in results/a/ and results/b/

Several logs are fitted together by ``omnijax.identify.fit_many`` (one batched evaluation per
solver round, the log axis sharded over the devices), with the same results as one fit each
(``--sequential``); a log that cannot be read gets its error line and the others go on.

Where things are found:

- With no LOG, the sample ``data/omni3.mcap`` and ``fitting/omni3.toml`` are looked for first
  under the current directory, then under the source checkout omnijax is installed from (the
  folder above the ``omnijax`` package), so ``omnijax fit`` works from anywhere in a clone.
- With a LOG and no ``--spec``, the first of these that exists is used: ``fitting/<stem>.toml``
  in the log's parent folder (the layout of ``data/`` and ``fitting/``) or beside the log,
  ``./fitting/<stem>.toml``, the checkout's ``fitting/<stem>.toml``, then ``<stem>.fit.toml``
  or ``<stem>.toml`` beside the log (not a simulation spec: ``data/`` keeps those there);
  else an error says where it looked. The spec used is named on stderr.

Output: progress on stderr (one updating line on a terminal, else a line per stage), the
reader's notes on stderr, the estimates table with warnings on stdout (``--json``: the report
body as one JSON line per log instead), and ``report.json`` plus PNG plots in ``--out``
(default ``./omnijax-out/<log stem>/``). Exit status: 0 converged, 1 the fit did not converge
(the report is still written), 2 bad input (missing or unreadable log, bad spec, an output
folder that cannot be used, a log that cannot tell anything: the robot at rest), 3 the fit
failed on a log it accepted (a cost that is not finite: one line names the stage, no report)
or, with ``--strict``, the fit has warnings (a failed model-adequacy check, an unidentifiable
parameter, an implausible estimate; the report is written), 130 interrupted. With several logs each log's failure is its own: it gets its line, the others
are fitted and reported, and the exit status is the worst of them.

The output folder (``--out DIR``, or each ``DIR/<log stem>/`` with several logs) holds one
run's outputs, never a mix of two:

- It is checked before anything is read or fitted: it must be a folder, or not exist under a
  folder, that this process can write in (else exit 2 naming the path). A folder that holds
  anything but an earlier fit's outputs (an omnijax ``report.json`` and PNGs) is refused: its
  files are the user's, and a fit never deletes or mixes its outputs with them. ``DIR`` with
  several logs may hold anything; only its ``<log stem>/`` folders are checked.
- The plots and ``report.json`` are written into a staging folder beside it
  (``DIR.tmp-<pid>-<random>``), renamed to ``DIR`` at the end. An earlier run's ``DIR`` is
  renamed aside first and deleted after, and ``omnijax fit: replaced the previous report in
  DIR`` is said on stderr, even with ``--quiet`` (files were deleted). An existing empty ``DIR``
  (or a mount point, or the current folder, which cannot or should not be renamed) is filled
  in place from a staging folder inside it instead, ``report.json`` last.
- An error or Ctrl-C before that leaves ``DIR`` as it was and removes the staging folder. If
  the final move itself fails (the folder changed during the fit), the error names the staging
  folder, which is kept with the outputs. The printed paths and the report's plot names are the
  final ones (the plots relative to the folder).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from omnijax.commands import add_cpu_devices
from omnijax.export import FILE_NAMES as EXPORT_FILE_NAMES  # light: no JAX
from omnijax.errors import FitError, InputError, SpecError

SAMPLE_LOG = Path("data") / "omni3.mcap"
SAMPLE_SPEC = Path("fitting") / "omni3.toml"
DEFAULT_OUT = Path("omnijax-out")
# A terminal progress line is redrawn at most this often: more is flicker, and each redraw is a
# write the fit's host loop waits for.
REDRAW_INTERVAL_S = 0.1
TICK_S = 0.5  # on a TTY, the line is redrawn at least this often even when the fit is silent


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare ``omnijax fit``'s arguments on ``parser``."""
    parser.add_argument("logs", nargs="*", metavar="LOG.mcap",
                        help="MCAP log(s) to fit (default: the sample data/omni3.mcap); several logs are "
                             "fitted together, one report each")
    parser.add_argument("--spec", metavar="SPEC.toml",
                        help="fit spec (default: fitting/<stem>.toml, else <stem>.fit.toml or <stem>.toml beside the log)")
    parser.add_argument("--out", metavar="DIR",
                        help="folder for report.json and the plots (default ./omnijax-out/<log stem>/; "
                             "with several logs, DIR/<log stem>/)")
    parser.add_argument("--json", action="store_true",
                        help="print the report as JSON on stdout (one line per log) instead of the table")
    parser.add_argument("--quiet", "-q", action="store_true",
                        help="no progress and no reader notes on stderr (warnings and errors still show)")
    parser.add_argument("--no-plots", action="store_true", help="write report.json only, no PNG plots")
    parser.add_argument("--mcap-out", action="store_true",
                        help="also write fit.mcap into the output folder: model wheel speeds and torques, residuals "
                             "and the fitted parameters on the log's own clock, to open beside the log (Foxglove)")
    parser.add_argument("--export", action="append", metavar="FORMAT",
                        help="also write what a robot's software reads, into the output folder: ros2_control "
                             "(ros2_control.yaml: mecanum_drive_controller or omni_wheel_drive_controller "
                             "parameters), urdf (inertial.urdf: the base link's <inertial>, the wheel joints' "
                             "<dynamics>), sysid (sysid.json: kS/kV/kA feedforward gains per axis and wheel, with "
                             "standard errors); comma-separated or repeated (omnijax.export)")
    parser.add_argument("--strict", action="store_true",
                        help="exit status 3 when the fit has any warning (a failed model-adequacy check, an "
                             "unidentifiable parameter, a suspicious estimate): for CI")
    parser.add_argument("--sequential", action="store_true",
                        help="with several logs, fit them one after another instead of together "
                             "(omnijax.identify.fit_many); the results are the same")
    add_cpu_devices(parser, "the logs fitted together are", cap=", at most one per log")
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not keep compiled code between runs (default: in $OMNIJAX_CACHE_DIR or "
                             "~/.cache/omnijax/jax, unless JAX_COMPILATION_CACHE_DIR is set)")


# ---------------------------------------------------------------------------------------------
# Finding files
# ---------------------------------------------------------------------------------------------

def checkout_root() -> Path:
    """The folder above the ``omnijax`` package: the repository root of a source checkout."""
    return Path(__file__).resolve().parent.parent.parent


def find_sample(cwd: Path | None = None) -> tuple[Path, Path]:
    """(log, spec) of the default sample, under ``cwd`` first, then the source checkout."""
    cwd = Path.cwd() if cwd is None else Path(cwd)
    roots = [cwd, checkout_root()]
    for root in roots:
        log, spec = root / SAMPLE_LOG, root / SAMPLE_SPEC
        if log.is_file() and spec.is_file():
            return log, spec
    where = " or ".join(str(r) for r in dict.fromkeys(roots))
    raise InputError(
        f"no LOG given and the sample {SAMPLE_LOG} with {SAMPLE_SPEC} is not under {where}; "
        f"run from the omnijax repository or pass LOG.mcap --spec SPEC.toml"
    )


def _stem(log: Path) -> str:
    return log.name[: -len(".mcap")] if log.name.endswith(".mcap") else log.stem or log.name


def spec_candidates(log: Path, cwd: Path | None = None) -> list[Path]:
    """Where a spec for ``log`` is looked for when none is given, in order.

    ``fitting/<stem>.toml`` comes first (in the log's parent folder, as for ``data/x.mcap`` and
    ``fitting/x.toml``; beside the log; in ``cwd``; in the source checkout), then a spec beside the
    log: ``<stem>.fit.toml``, then ``<stem>.toml``. The fitting/ folder wins because ``data/``
    keeps the *simulation* spec of each sample log as ``<stem>.toml`` beside it.
    """
    cwd = Path.cwd() if cwd is None else Path(cwd)
    stem = _stem(log)
    here = log.parent
    paths = [
        here.parent / "fitting" / f"{stem}.toml",
        here / "fitting" / f"{stem}.toml",
        cwd / "fitting" / f"{stem}.toml",
        checkout_root() / "fitting" / f"{stem}.toml",
        here / f"{stem}.fit.toml",
        here / f"{stem}.toml",
    ]
    unique: dict[str, Path] = {}
    for p in paths:
        unique.setdefault(os.path.normpath(os.path.abspath(p)), p)
    return list(unique.values())


# Tables of an ``omnijax simulate`` spec that a fit spec never has: such a file beside a log
# made it, and is not the spec to fit it with.
_SIMULATION_TABLES = ("drive", "rates", "controller", "clock", "dropouts")


def _is_simulation_spec(path: Path) -> bool:
    import tomllib

    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError):
        return False  # let the spec reader say what is wrong with it
    return any(key in table for key in _SIMULATION_TABLES)


def find_spec(log: Path, cwd: Path | None = None) -> Path:
    """The spec for ``log``: the first of :func:`spec_candidates` that exists, else an error."""
    candidates = spec_candidates(log, cwd)
    stem = _stem(log)
    plain_beside = log.parent / f"{stem}.toml"
    for p in candidates:
        if not p.is_file() or (p == plain_beside and _is_simulation_spec(p)):
            continue
        return p
    raise SpecError(
        f"no fit spec for {log}: looked for fitting/{stem}.toml and {stem}.fit.toml or {stem}.toml "
        f"beside it ({', '.join(str(p) for p in candidates)}); pass --spec SPEC.toml"
    )


def _resolve_truth(truth, spec_path: Path | None) -> Path | None:
    """The truth file the spec names: as given if it exists, else relative to the spec's folder."""
    if truth is None:
        return None
    truth = Path(truth)
    if truth.is_absolute() or truth.is_file() or spec_path is None:
        return truth
    beside = Path(spec_path).parent / truth
    return beside if beside.is_file() else truth


# ---------------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------------

def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc; None elsewhere): the import cost before ``run``."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        start_ticks = int(fields[19])  # field 22 of proc(5), counted after "pid (comm)"
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


class Progress:
    """Renders the fit's progress on a stream: one line redrawn in place on a TTY, else a line per stage.

    Called as ``progress(stage, step, total, cost)`` (the ``omnijax.identify.fit`` callback);
    :meth:`stage` marks the command's own stages (reading, report, plots). On a TTY a
    background thread also redraws the line every :data:`TICK_S` seconds, so the elapsed time
    keeps moving through long silent steps (compilation) and a person sees it is alive.
    """

    def __init__(self, stream=None, enabled: bool = True, label: str = "omnijax fit", tick: bool = True):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.label = label
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.start = time.perf_counter()
        self.current: str | None = None
        self.stage_start = self.start
        self.stages: dict[str, float] = {}
        self._state: tuple = ("", 0, None, None)
        self._last_draw = 0.0
        self._width = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker = None
        if self.enabled and self.tty and tick:
            self._ticker = threading.Thread(target=self._tick, name="omnijax-progress", daemon=True)
            self._ticker.start()

    def _tick(self) -> None:
        while not self._stop.wait(TICK_S):
            with self._lock:
                if self.current is not None and not self._stop.is_set():
                    self._draw(time.perf_counter())

    def _close_stage(self, now: float) -> None:
        if self.current is not None:
            self.stages[self.current] = self.stages.get(self.current, 0.0) + now - self.stage_start

    def _write_line(self, text: str, final: bool = False) -> None:
        if not self.enabled:
            return
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad + ("\n" if final else ""))
            self._width = 0 if final else len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def _draw(self, now: float) -> None:
        stage, step, total, cost = self._state
        parts = [f"{self.label} [{now - self.start:6.1f} s] {stage}"]
        if step:
            parts.append(f"iteration {step}" + (f"/{total}" if total else ""))
        if cost is not None:
            parts.append(f"cost {cost:.6g}")
        self._last_draw = now
        self._write_line("  ".join(parts))

    def note(self, text: str) -> None:
        """Print ``text`` on its own line (above the progress line on a TTY)."""
        if not self.enabled:
            return
        with self._lock:
            if self.tty and self._width:
                self.stream.write("\r" + " " * self._width + "\r")
                self._width = 0
                self._last_draw = 0.0  # redraw the progress line at the next call
            self.stream.write(text + "\n")
            self.stream.flush()

    def stage(self, name: str) -> None:
        """Start the command's own stage ``name`` (closes the previous one)."""
        self(name, 0, None, None)

    def __call__(self, stage: str, step: int = 0, total: int | None = None, cost: float | None = None) -> None:
        with self._lock:
            now = time.perf_counter()
            changed = stage != self.current
            if changed:
                self._close_stage(now)
                self.current, self.stage_start = stage, now
            self._state = (stage, step, total, cost)
            if self.tty:
                if changed or now - self._last_draw >= REDRAW_INTERVAL_S:
                    self._draw(now)
            elif changed:
                self._write_line(f"{self.label} [{now - self.start:6.1f} s] {stage}")

    def abort(self) -> None:
        """Stop redrawing and clear the progress line (before an error message is printed)."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
        with self._lock:
            if self.enabled and self.tty and self._width:
                self.stream.write("\r" + " " * self._width + "\r")
                self.stream.flush()
                self._width = 0
            self.current = None

    def finish(self, message: str = "done") -> dict[str, float]:
        """End the last stage, print ``message`` and return {stage: seconds}."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
        with self._lock:
            now = time.perf_counter()
            self._close_stage(now)
            self.current = None
            self._write_line(f"{self.label} [{now - self.start:6.1f} s] {message}", final=True)
        return dict(self.stages)


# ---------------------------------------------------------------------------------------------
# Output folders
# ---------------------------------------------------------------------------------------------

REPORT_NAME = "report.json"
HTML_NAME = "report.html"  # the page a person reads (omnijax.identify.html), beside report.json
MCAP_NAME = "fit.mcap"  # --mcap-out: the fit on the log's clock (omnijax.identify.mcap_out)
_OURS = (REPORT_NAME, HTML_NAME, MCAP_NAME) + tuple(EXPORT_FILE_NAMES.values())  # --export's files too
# Names of the staging folders made inside an output folder filled in place: one a killed run
# left there is still ours, and does not make the folder look like the user's.
_INSIDE_PREFIX = ".omnijax-"


def _out_label(out: Path, given: str | None, log: Path | None = None) -> str:
    """How an error names an output folder: by the argument it came from (``given``, the
    ``--out`` value; None for the default), and by its log where one --out holds several."""
    if given is None:
        return f"the output folder {out} (the default of --out)"
    return f"--out {given}" if log is None else f"--out {given} (its folder {out} for {log})"


def _is_omnijax_report(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8") as f:
            body = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(body, dict) and "omnijax_version" in body and "schema" in body


def _holds(folder: Path) -> tuple[str, list[str]]:
    """What an existing folder holds: ("empty" | "output" | "other", the entries that are not ours)."""
    names = sorted(n for n in os.listdir(folder) if not n.startswith(_INSIDE_PREFIX))
    if not names:
        return "empty", names
    ours = all(n in _OURS or (n.endswith(".png") and not (folder / n).is_symlink()
                                                 and (folder / n).is_file())
               for n in names)
    if ours and REPORT_NAME in names and _is_omnijax_report(folder / REPORT_NAME):
        return "output", names
    return "other", [n for n in names if n not in _OURS and not n.endswith(".png")] or names


def _check_writable(folder: Path, label: str) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{label}: expected a folder this user can write in, but {folder} is not writable")


def _fills_in_place(real: Path, holds: str) -> bool:
    """Whether an existing folder is filled where it is rather than replaced by a renamed one.

    An empty folder may be a fresh mount or the folder the user works in, and a mount point or
    the current folder cannot (or should not) be renamed away, so those keep their inode.
    """
    if holds == "empty" or os.path.ismount(real):
        return True
    try:
        return os.path.commonpath([os.path.realpath(os.getcwd()), str(real)]) == str(real)
    except (OSError, ValueError):  # no current folder (deleted), or another drive
        return False


def check_out_dir(out: Path, label: str | None = None) -> str:
    """Refuse an output folder a fit could not fill, before any work; what it holds now.

    Returns "new" (not there), "empty" or "output" (an earlier fit's report.json and PNGs).
    Raises InputError, one line naming ``label`` (the argument; default ``--out OUT``) and the
    path, where ``out`` or a folder above it is not a folder, cannot be written in, or ``out``
    holds files that are not an omnijax fit's (never deleted, never mixed with a fit's outputs).
    """
    out = Path(out)
    label = label or f"--out {out}"
    if os.path.lexists(out) and not out.is_dir():
        kind = "a file" if out.is_file() else "not a folder"
        raise InputError(f"{label}: expected a folder for report.json and the plots, but {out} is {kind}")
    if out.is_dir():
        holds, names = _holds(out)
        if holds == "other":
            shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
            raise InputError(
                f"{label}: expected a new or empty folder or an earlier omnijax fit's output folder (report.json "
                f"and PNGs), but {out} is not empty and not an omnijax output folder (it holds {shown}); its files "
                f"are left alone: pass another --out"
            )
        real = Path(os.path.realpath(out))
        _check_writable(out, label)
        if not _fills_in_place(real, holds):
            _check_writable(real.parent, label)
        return holds
    above = out.parent
    while not os.path.lexists(above) and above != above.parent:
        above = above.parent
    if not above.is_dir():
        kind = "a file" if above.is_file() else "not a folder"
        raise InputError(f"{label}: expected a folder to create {out} in, but {above} is {kind}")
    _check_writable(above, label)
    return "new"


class OutputFolder:
    """One run's output folder, written in a staging folder and moved into place at the end.

    :meth:`open` checks the folder again (it may have changed during the fit) and returns the
    staging folder to write into; :meth:`commit` moves what it holds into place and says whether
    an earlier run's report was replaced; :meth:`discard` removes it, the folder untouched.
    """

    def __init__(self, out: Path, label: str | None = None):
        self.out = Path(out)
        self.label = label or f"--out {self.out}"
        self.staging: Path | None = None
        self._in_place = False

    def open(self) -> Path:
        holds = check_out_dir(self.out, self.label)
        # Through a symbolic link to the folder it names: the link stays, the folder is replaced.
        real = Path(os.path.realpath(self.out))
        self._in_place = holds != "new" and _fills_in_place(real, holds)
        where = real if self._in_place else real.parent
        prefix = f"{_INSIDE_PREFIX}tmp-{os.getpid()}-" if self._in_place else f"{real.name}.tmp-{os.getpid()}-"
        try:
            where.mkdir(parents=True, exist_ok=True)
            self.staging = Path(tempfile.mkdtemp(dir=where, prefix=prefix))
        except OSError as error:
            raise InputError(f"{self.label}: cannot create a folder in {where} ({error.strerror or error})") from error
        return self.staging

    def commit(self) -> bool:
        """Move the staged outputs into place; True when they replaced an earlier run's report."""
        staging = self.staging
        try:
            holds = check_out_dir(self.out, self.label)
            real = Path(os.path.realpath(self.out))
            if self._in_place:
                _fill(staging, real)
            else:
                _swap(staging, real, holds)
        except (InputError, OSError) as error:
            # The fit's work is kept, not thrown away over its last step.
            self.staging = None
            reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)
            raise InputError(f"{self.label}: could not move this run's outputs into {self.out} ({reason}); "
                             f"they are in {staging}") from error
        self.staging = None
        return holds == "output"

    def discard(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None


def _swap(staging: Path, real: Path, holds: str) -> None:
    """Rename ``staging`` to ``real``, an earlier ``real`` renamed aside first and deleted after."""
    if holds == "new":
        os.rename(staging, real)
        return
    aside = Path(tempfile.mkdtemp(dir=real.parent, prefix=f"{real.name}.old-{os.getpid()}-"))
    previous = aside / real.name
    try:
        os.rename(real, previous)
    except BaseException:
        os.rmdir(aside)
        raise
    try:
        os.rename(staging, real)
    except BaseException:
        os.rename(previous, real)
        os.rmdir(aside)
        raise
    shutil.rmtree(aside, ignore_errors=True)


def _fill(staging: Path, real: Path) -> None:
    """Move ``staging``'s files (inside ``real``) into ``real``, an earlier run's set aside and deleted.

    The old report goes first and the new one last: whenever ``real`` holds a report.json, it
    holds that report's whole run. An error or interrupt moves everything back.
    """
    previous = sorted((n for n in os.listdir(real) if real / n != staging), key=lambda n: n != REPORT_NAME)
    aside = Path(tempfile.mkdtemp(dir=real, prefix=f"{_INSIDE_PREFIX}old-{os.getpid()}-")) if previous else None
    moved_out: list[str] = []
    moved_in: list[str] = []
    try:
        for name in previous:
            os.rename(real / name, aside / name)
            moved_out.append(name)
        for name in sorted(os.listdir(staging), key=lambda n: n == REPORT_NAME):
            os.rename(staging / name, real / name)
            moved_in.append(name)
    except BaseException:
        for name in reversed(moved_in):
            os.rename(real / name, staging / name)
        for name in reversed(moved_out):
            os.rename(aside / name, real / name)
        if aside is not None:
            os.rmdir(aside)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)
    os.rmdir(staging)


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------

def compile_cache_dir() -> Path:
    """Where ``omnijax fit`` keeps compiled XLA code between runs: $OMNIJAX_CACHE_DIR/jax, else
    $XDG_CACHE_HOME/omnijax/jax, else ~/.cache/omnijax/jax."""
    root = os.environ.get("OMNIJAX_CACHE_DIR")
    if root:
        return Path(root) / "jax"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "omnijax" / "jax"


def enable_compile_cache() -> str | None:
    """Switch on JAX's persistent compilation cache for this process; returns its folder.

    Compiling the fit's residual and Jacobian costs seconds, a large share of a short command's
    time, and is the same work every run: the cache turns it into a file read from the second
    run on. Done here, when the command runs, never at import (a library must not change its
    user's JAX configuration). A folder the user set through JAX_COMPILATION_CACHE_DIR is kept.
    """
    import jax

    current = jax.config.jax_compilation_cache_dir
    try:
        if not current:
            path = compile_cache_dir()
            path.mkdir(parents=True, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", str(path))
            current = str(path)
        # Every compiled function, not only those over 1 s: the fit's few dozen small ones add up.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except (OSError, AttributeError):  # unwritable home, or a JAX without these options: no cache
        return None
    try:
        # Beside it, the fit's traced programs (omnijax.identify.programs): a warm run then skips
        # tracing the fit's Python as well as compiling it.
        from omnijax.identify import programs

        programs.enable(Path(current).parent / "programs")
    except OSError:
        pass
    return current


def _check_wheel_count(log, spec, log_path: Path, spec_path: Path) -> None:
    """The log's joint count must be the spec's wheel count (checked before any fitting work)."""
    if log.joints is None:
        return  # the fit says what a log without joint states leaves it
    n_log = int(np.shape(log.joints.position)[1])
    n_spec = spec.robot.n_wheels
    if n_log != n_spec:
        names = ", ".join(log.joints.names)
        raise InputError(
            f"{log_path}: channel {log.joints.topic or '?'} has {n_log} wheel joints ({names}) but the fit spec "
            f"{spec_path} describes a robot with {n_spec} wheels"
        )


def _preload(plots: bool):
    """Import scipy.special (the intervals' t quantile, read in the fit's assembly: 0.2 s) and,
    with ``plots``, matplotlib's Agg canvas with one tiny figure drawn (``plots.warm_up``: ~1 s
    of a first plot on 2 cores), in a thread while the fit runs (its compiled stages release the
    GIL); a failure here is left to the assembly and the real plots."""
    import threading

    def load():
        try:
            import scipy.special  # noqa: F401

            if plots:
                from omnijax.identify.plots import warm_up

                warm_up()
        except Exception:  # pragma: no cover - the assembly and write_plots import again and report it
            pass

    thread = threading.Thread(target=load, name="omnijax-preload", daemon=True)
    thread.start()
    return thread


def _say(text: str, stream=None) -> None:
    stream = sys.stderr if stream is None else stream
    stream.write(text + "\n")
    stream.flush()


def fit_one(log_path: Path, spec_path: Path, out_dir: Path, *, as_json: bool = False, quiet: bool = False,
            plots: bool = True, startup_s: float | None = None, compile_cache: str | None = None,
            jax_import_s: float | None = None, out_label: str | None = None,
            strict: bool = False, mcap_out: bool = False, exports: tuple[str, ...] = ()) -> tuple[int, dict]:
    """Fit one log with one spec, print the result, write report.json and plots; (exit status, report).

    Arguments:
        log_path: the MCAP log.
        spec_path: its fit spec (TOML).
        out_dir: folder for report.json and the PNGs: checked before the log is read, replaced
            whole at the end (see the module's docstring).
        as_json: print the report body as one JSON line on stdout instead of the table.
        quiet: no progress or reader notes on stderr.
        plots: write the PNG plots.
        startup_s: seconds the process spent before the command ran (imports), for the timings.
        compile_cache: the persistent compilation cache folder in use (recorded in the report).
        jax_import_s: seconds ``import jax`` took before this call, for the timings.
        out_label: how errors about ``out_dir`` name it (default ``--out OUT_DIR``).
        strict: a fit with warnings is exit status 3 (its report still written).
        mcap_out: also write fit.mcap (``omnijax.identify.mcap_out``) into ``out_dir``.
        exports: formats of :mod:`omnijax.export` to write into ``out_dir`` ("ros2_control", "urdf", "sysid").
    """
    check_out_dir(out_dir, out_label)
    progress = Progress(enabled=not quiet)
    try:
        return _fit_one(progress, log_path, spec_path, out_dir, as_json=as_json, quiet=quiet, plots=plots,
                        startup_s=startup_s, compile_cache=compile_cache, jax_import_s=jax_import_s,
                        out_label=out_label, strict=strict, mcap_out=mcap_out, exports=exports)
    except BaseException:
        progress.abort()  # no redraw over the error line the CLI prints next
        raise


def _fit_one(progress: Progress, log_path: Path, spec_path: Path, out_dir: Path, *, as_json: bool, quiet: bool,
             plots: bool, startup_s: float | None, compile_cache: str | None,
             jax_import_s: float | None, out_label: str | None = None, strict: bool = False,
             mcap_out: bool = False, exports: tuple[str, ...] = ()) -> tuple[int, dict]:
    job = _read_job(progress, log_path, spec_path, quiet=quiet, startup_s=startup_s, jax_import_s=jax_import_s,
                    exports=exports)
    from omnijax.identify import fit

    # matplotlib's import and warm-up (Python: it holds the GIL) start with the fit's first stage
    # report, once the log's preparation (Python too) is done: started before it, they slowed that
    # preparation from 0.1-0.2 s to 0.4-0.6 s on the 10-minute log (2 cores), where beside the
    # compiled stages they cost little (measured: 4.51 -> 4.09 s, the mean of five warm runs).
    started = []

    def report_progress(*args):
        if not started:
            started.append(_preload(plots))
        progress(*args)

    t = time.perf_counter()
    progress.stage("preparing the data and compiling the model")
    result = fit(job["log"], job["spec"], progress=report_progress)
    preload = started[0] if started else None
    job["timings"]["fit_total_s"] = time.perf_counter() - t
    return _write_job(progress, job, result, out_dir, as_json=as_json, plots=plots, preload=preload,
                      compile_cache=compile_cache, startup_s=startup_s, out_label=out_label, strict=strict,
                      mcap_out=mcap_out, exports=exports)


def _read_job(progress: Progress, log_path: Path, spec_path: Path, *, quiet: bool,
              startup_s: float | None = None, jax_import_s: float | None = None, exports: tuple[str, ...] = ()) -> dict:
    """Read a spec, its log and its truth file: the inputs of one fit, with their timings.

    An export the spec's layout cannot have (``omnijax.export.check_exportable``) is refused here,
    before the fit."""
    timings: dict[str, float] = {}
    if startup_s is not None:
        timings["startup_s"] = startup_s
    if jax_import_s is not None:
        timings["import_jax_s"] = jax_import_s
    t = time.perf_counter()
    progress.stage("importing")
    from omnijax.identify import load_spec
    from omnijax.identify import report as reporting
    from omnijax.logs import read_log

    timings["import_s"] = time.perf_counter() - t

    t = time.perf_counter()
    progress.stage("reading spec")
    spec = load_spec(spec_path)
    progress.stage("reading log")
    log = read_log(log_path, spec.mapping)
    timings["read_s"] = time.perf_counter() - t
    if not quiet:
        for note in log.notes:
            progress.note(f"note: {note}")
    _check_wheel_count(log, spec, log_path, spec_path)
    if exports:
        from omnijax.export import check_exportable

        check_exportable(spec.robot, exports)
    truth_path = _resolve_truth(getattr(spec, "truth", None), spec_path)
    truth = reporting.load_truth(truth_path) if truth_path is not None else None
    return {"log_path": log_path, "spec_path": spec_path, "spec": spec, "log": log, "truth": truth,
            "timings": timings}


def _write_job(progress: Progress, job: dict, result, out_dir: Path, *, as_json: bool, plots: bool,
               preload=None, compile_cache: str | None = None, startup_s: float | None = None,
               out_label: str | None = None, strict: bool = False, mcap_out: bool = False,
               exports: tuple[str, ...] = ()) -> tuple[int, dict]:
    """Plots, report.json and the printed table of one fit; (exit status, report).

    The files are written into a staging folder and moved to ``out_dir`` only once all are
    there (:class:`OutputFolder`); what is printed names them where they end up.
    """
    from omnijax.identify import report as reporting

    log_path, spec_path, spec, log, truth = (job[k] for k in ("log_path", "spec_path", "spec", "log", "truth"))
    timings = job["timings"]
    out_dir = Path(out_dir)
    folder = OutputFolder(out_dir, out_label)
    staging = folder.open()
    try:
        t = time.perf_counter()
        written = []
        names = getattr(log.joints, "names", None) if log.joints is not None else None
        if plots:
            progress.stage("writing plots")
            if preload is not None:
                preload.join()
            from omnijax.identify.plots import write_plots

            written = write_plots(result, staging, joint_names=names, parallel=True)
        timings["plots_s"] = time.perf_counter() - t
        progress.stage("writing report")
        t = time.perf_counter()
        report = reporting.build_report(result, spec=spec, log_path=log_path, log_notes=log.notes, truth=truth,
                                        timings=timings, plots=[p.name for p in written])
        timings["report_s"] = time.perf_counter() - t
        exported = []
        if exports:
            progress.stage("writing exports")
            from omnijax.export import write_exports

            exported, export_warnings = write_exports(
                staging, exports, result, joint_names=names,
                actuator=spec.torque.actuator(result.robot.n_wheels), source=str(log_path))
            report["warnings"] = list(report["warnings"]) + export_warnings
            report["exports"] = [p.name for p in exported]
        total = time.perf_counter() - progress.start
        report["timings"].update({"report_s": timings["report_s"], "command_s": total})
        report["compile_cache"] = compile_cache
        if startup_s is not None:
            # process start to now: interpreter, `import jax`, the cache setup, then this function
            report["timings"]["total_s"] = (process_age_s() or startup_s + total)
        from omnijax.identify.html import write_html

        body = reporting.to_json_safe(report)
        write_html(body, staging / HTML_NAME, plots={p.name: p for p in written})
        if mcap_out:
            progress.stage("writing fit.mcap")
            from omnijax.identify.mcap_out import write_fit_mcap

            write_fit_mcap(staging / MCAP_NAME, result, log, body)
        reporting.write_report(report, staging / REPORT_NAME)
        replaced = folder.commit()
    except BaseException:
        folder.discard()
        progress.abort()  # no redraw over the error line printed next
        raise
    report_path = out_dir / REPORT_NAME
    written = [out_dir / p.name for p in written]
    progress.finish(f"done in {total:.1f} s: {report_path}" + (f" and {len(written)} plots" if written else ""))
    if replaced:
        # Said even with --quiet: the earlier run's files were deleted.
        _say(f"omnijax fit: replaced the previous report in {out_dir}")

    warnings = report["warnings"]
    if as_json:
        sys.stdout.write(json.dumps(reporting.to_json_safe(report), ensure_ascii=False, allow_nan=False) + "\n")
        for w in warnings:
            _say(f"omnijax fit: warning: {w}")
    else:
        lines = [f"omnijax fit: {log_path} with {spec_path}", reporting.format_summary(result, truth)]
        if warnings:
            lines += ["", "warnings:"] + [f"  - {w}" for w in warnings]
        lines += ["", f"report: {report_path}", f"page:   {out_dir / HTML_NAME}"]
        if mcap_out:
            lines.append(f"mcap:   {out_dir / MCAP_NAME}")
        if exported:
            lines.append(f"export: {', '.join(str(out_dir / p.name) for p in exported)}")
        if written:
            lines.append(f"plots:  {', '.join(str(p) for p in written)}")
        sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()
    if not result.converged:
        _say(f"omnijax fit: error: the fit of {log_path} did not converge after {result.iterations} "
             f"iterations ({result.message}); the estimates are not to be trusted")
        return 1, report
    if strict and warnings:
        _say(f"omnijax fit: error: --strict: the fit of {log_path} has {len(warnings)} warning(s), the first: "
             f"{' '.join(warnings[0].split())}")
        return 3, report
    return 0, report


def run(args: argparse.Namespace) -> int:
    """Run ``omnijax fit``; returns 0 (converged), 1 (did not converge), 2 (bad input) or 3 (a fit failed)."""
    startup_s = process_age_s()
    # Arguments first: a mistyped path is refused at once, before a second of importing JAX.
    if not args.logs:
        log, spec = find_sample()
        if args.spec:
            spec = Path(args.spec)
        jobs = [(log, spec)]
    else:
        jobs = []
        for name in args.logs:
            log = Path(name)
            if not log.exists():
                raise InputError(f"log file {log}: no such file")
            jobs.append((log, Path(args.spec) if args.spec else None))
    if args.spec and not Path(args.spec).is_file():
        raise SpecError(f"fit spec {args.spec}: no such file")
    from omnijax.export import parse_formats

    args.export = parse_formats(args.export)
    several = len(jobs) > 1
    status = 0
    used: set[str] = set()
    planned = []  # (log, spec, out, label) with the spec found and one folder per log
    for log, spec in jobs:
        # One folder per log, by stem; logs that share a stem (run1/log.mcap, run2/log.mcap) get -2, -3, ...
        stem, k = _stem(log), 1
        while (name := stem if k == 1 else f"{stem}-{k}") in used:
            k += 1
        used.add(name)
        try:
            if spec is None:
                spec = find_spec(log)
                if not args.quiet:
                    _say(f"omnijax fit: using the fit spec {spec} for {log}")
        except InputError as error:
            if not several:
                raise
            _say(f"omnijax fit: error: {' '.join(str(error).split())}")
            status = 2
            continue
        if args.out is None:
            out = DEFAULT_OUT / name
        else:
            out = Path(args.out) / name if several else Path(args.out)
        planned.append((log, spec, out, _out_label(out, args.out, log if several else None)))
    # Every output folder before the work (and before importing JAX): a bad --out found after a
    # long fit costs the fit.
    for _, _, out, label in planned:
        check_out_dir(out, label)
    if not planned:
        return status
    t = time.perf_counter()
    import jax  # noqa: F401  (the bulk of the import cost, timed on its own)

    jax_import_s = time.perf_counter() - t
    cache = None if args.no_compile_cache else enable_compile_cache()
    batched = several and not args.sequential
    if cache is not None and not batched:
        from omnijax.identify import programs

        # The last run's executables, loaded in a thread while the log is read (a batched fit
        # runs programs of its own, which this cache does not hold).
        programs.prefetch()
    if batched:
        from omnijax import sharding

        # Before any JAX work: the logs are sharded over the host devices, and XLA:CPU runs
        # one device's loops on one core (benchmarks/bench_fleet.py: 1.9-2.3x faster evaluations
        # on 2 host devices).
        sharding.split_cpu(args.cpu_devices, at_most=len(jobs))
        return max(status, _run_batched(args, planned, cache, startup_s, jax_import_s))
    for log, spec, out, label in planned:
        try:
            code, _ = fit_one(log, spec, out, as_json=args.json, quiet=args.quiet, plots=not args.no_plots,
                              startup_s=startup_s, compile_cache=cache, jax_import_s=jax_import_s,
                              out_label=label, strict=args.strict, mcap_out=args.mcap_out, exports=args.export)
        except (InputError, FitError) as error:
            if not several:
                raise
            # With several logs, a bad one is reported like the CLI would and the rest still run.
            _say(f"omnijax fit: error: {' '.join(str(error).split())}")
            code = 2 if isinstance(error, InputError) else 3
        status = max(status, code)
        startup_s = jax_import_s = None  # the process start cost belongs to the first fit only
    return status


def _run_batched(args: argparse.Namespace, planned, cache, startup_s, jax_import_s) -> int:
    """Several logs: read each, fit them together with ``fit_many``, then report each robot.

    A log that cannot be read (or does not match its spec) is reported on its own line with
    status 2 and left out; the others are still fitted.
    """
    status = 0
    progress = Progress(enabled=not args.quiet)
    ready = []
    try:
        for log_path, spec_path, out, label in planned:
            try:
                job = _read_job(progress, log_path, spec_path, quiet=args.quiet,
                                startup_s=startup_s, jax_import_s=jax_import_s, exports=args.export)
            except InputError as error:
                progress.abort()
                _say(f"omnijax fit: error: {' '.join(str(error).split())}")
                status = 2
                progress = Progress(enabled=not args.quiet)
                continue
            startup_s = jax_import_s = None
            ready.append((job, out, label))
        if not ready:
            return status
        from omnijax.identify import fit_many

        t = time.perf_counter()
        import jax

        progress.stage(f"fitting {len(ready)} logs together on {len(jax.devices())} device(s)")
        # errors="return": a log that cannot be fitted (at rest, a cost that overflows) gets its
        # own line below; it once took the whole batch down with it.
        results = fit_many([job["log"] for job, _, _ in ready], [job["spec"] for job, _, _ in ready],
                           progress=progress, errors="return")
        elapsed = time.perf_counter() - t
        progress.finish(f"fitted {len(ready)} logs in {elapsed:.1f} s")
    except BaseException:
        progress.abort()
        raise
    for (job, out, label), result in zip(ready, results):
        if isinstance(result, (InputError, FitError)):
            message = " ".join(str(result).split())
            # fit_many names the log by its index in the batch; the CLI names it by its path.
            message = message.split("): ", 1)[1] if message.startswith("logs[") and "): " in message else message
            _say(f"omnijax fit: error: {message}")
            status = max(status, 2 if isinstance(result, InputError) else 3)
            continue
        job["timings"]["fit_total_s"] = elapsed  # the batch's, shared by its logs
        job["timings"]["batch_size"] = len(ready)
        try:
            code, _ = _write_job(Progress(enabled=not args.quiet), job, result, out, as_json=args.json,
                                 plots=not args.no_plots, compile_cache=cache, out_label=label,
                                 strict=args.strict, mcap_out=args.mcap_out, exports=args.export)
        except InputError as error:
            # An output folder that changed during the batch: the other logs' reports still go out.
            _say(f"omnijax fit: error: {' '.join(str(error).split())}")
            code = 2
        status = max(status, code)
    return status
