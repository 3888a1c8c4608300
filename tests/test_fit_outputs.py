"""`omnijax fit`'s output folders: refused before the work, written whole or not at all.

One real fit of the short sample (``first_fit``, with plots) gives the folder an earlier run
leaves and a real FitResult; one more real fit replaces that folder with ``--no-plots``. The
other tests hand the command that result through a stand-in ``omnijax.identify.fit`` (and
``fit_many``), since what they check happens after the fit. The no-work tests replace the
readers and the fit with stand-ins that fail the test when called.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import time
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from omnijax.cli import main

ROOT = Path(__file__).resolve().parent.parent
SHORT_LOG = ROOT / "data" / "omni3_short.mcap"
SHORT_SPEC = ROOT / "fitting" / "omni3_short.toml"
STEM = "omni3_short"
REPLACED = "omnijax fit: replaced the previous report in"

pytestmark = pytest.mark.skipif(
    not (SHORT_LOG.is_file() and SHORT_SPEC.is_file()),
    reason="the short sample data/omni3_short.mcap and fitting/omni3_short.toml are not there",
)


def run_cli(*argv) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``omnijax fit ARGV`` in this process, without the
    persistent compilation cache (a process-wide JAX setting the other test modules must not see)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["fit", *map(str, argv), "--no-compile-cache"])
    return code, out.getvalue(), err.getvalue()


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes)."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if "error:" in line]


@pytest.fixture(scope="module")
def first_fit(tmp_path_factory):
    """A real fit with plots into a new folder: its outputs, printed text and FitResult."""
    import omnijax.identify as identify

    out = tmp_path_factory.mktemp("first") / "short"
    real_fit, results = identify.fit, []

    def recording_fit(*args, **kwargs):
        results.append(real_fit(*args, **kwargs))
        return results[-1]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(identify, "fit", recording_fit)
        code, stdout, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out)
    assert code == 0, stderr
    assert len(results) == 1
    return SimpleNamespace(out=out, stdout=stdout, stderr=stderr, result=results[0], files=snapshot(out))


@pytest.fixture
def canned(first_fit, monkeypatch):
    """``fit`` and ``fit_many`` answer at once with the first fit's result."""
    import omnijax.identify as identify

    calls = []

    def fit(log, spec, **kwargs):
        calls.append(1)
        return first_fit.result

    def fit_many(logs, specs, **kwargs):
        calls.append(len(logs))
        return [first_fit.result for _ in logs]

    monkeypatch.setattr(identify, "fit", fit)
    monkeypatch.setattr(identify, "fit_many", fit_many)
    return calls


@pytest.fixture
def no_work(monkeypatch):
    """Reading a spec or a log, or fitting, fails the test: the command must stop before."""
    import omnijax.identify as identify
    import omnijax.logs as logs

    def refuse(*args, **kwargs):
        raise AssertionError("the command read or fitted before refusing its output folder")

    for module, name in ((identify, "load_spec"), (identify, "fit"), (identify, "fit_many"), (logs, "read_log")):
        monkeypatch.setattr(module, name, refuse)


# ---------------------------------------------------------------------------------------------
# Refused before the work
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["out is a file", "a parent is a file", "several logs, out is a file"])
def test_out_naming_a_file_is_refused_before_any_work(tmp_path, no_work, case):
    taken = tmp_path / "taken"
    taken.write_text("my notes\n")
    logs = [SHORT_LOG]
    if case.startswith("several"):
        other = tmp_path / "second.mcap"
        shutil.copyfile(SHORT_LOG, other)
        logs.append(other)
    out = taken / "sub" / "deeper" if case == "a parent is a file" else taken
    t = time.perf_counter()
    code, stdout, stderr = run_cli(*logs, "--spec", SHORT_SPEC, "--out", out)
    elapsed = time.perf_counter() - t
    assert code == 2, stderr
    errors = error_lines(stderr)
    assert len(errors) == 1 and "Traceback" not in stderr, stderr
    assert "--out" in errors[0] and str(taken) in errors[0] and "is a file" in errors[0], errors[0]
    assert stdout == "" and "omnijax fit [" not in stderr  # no stage of the fit began
    assert elapsed < 5.0, elapsed  # refused at once (a fit of the short sample takes 10-20 s)
    assert taken.read_text() == "my notes\n"
    assert sorted(os.listdir(tmp_path)) == sorted(["taken"] + (["second.mcap"] if len(logs) > 1 else []))


@pytest.mark.parametrize("files", [
    {"notes.txt": b"mine\n"},
    {"report.json": b'{"mine": true}\n', "figure.png": b"not an omnijax plot"},  # another tool's report
], ids=["own files", "another tool's report.json"])
def test_folder_of_other_files_is_refused_and_left_alone(tmp_path, no_work, files):
    out = tmp_path / "mine"
    (out / "sub").mkdir(parents=True)
    for name, data in files.items():
        (out / name).write_bytes(data)
    before = snapshot(out)
    code, stdout, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out)
    assert code == 2, stderr
    errors = error_lines(stderr)
    assert len(errors) == 1, stderr
    assert f"--out {out}" in errors[0] and "not empty" in errors[0] and "omnijax" in errors[0], errors[0]
    assert snapshot(out) == before and (out / "sub").is_dir()
    assert sorted(os.listdir(tmp_path)) == ["mine"]


# ---------------------------------------------------------------------------------------------
# report.html, read with a real HTML parser
# ---------------------------------------------------------------------------------------------

class _Page(HTMLParser):
    """The parts of report.html a test reads: section ids, table rows per section, embedded images."""

    VOID = {"meta", "img", "br", "link", "hr"}  # elements without an end tag

    def __init__(self):
        super().__init__()
        self.sections, self.rows, self.images, self.open = [], {}, [], []
        self._section, self._row, self._cell = None, None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag not in self.VOID:
            self.open.append(tag)
        if tag == "section":
            self._section = attrs["id"]
            self.sections.append(self._section)
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""
        elif tag == "img":
            self.images.append((attrs.get("alt"), attrs.get("src", "")))

    def handle_endtag(self, tag):
        assert self.open and self.open[-1] == tag, (self.open[-3:], tag)  # well formed
        self.open.pop()
        if tag in ("td", "th") and self._row is not None:
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr":
            self.rows.setdefault(self._section, []).append(self._row)
            self._row = None

    def handle_startendtag(self, tag, attrs):  # <img ... /> is not used, but parse it right if it is
        self.handle_starttag(tag, attrs)
        if tag not in self.VOID:
            self.open.pop()

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def test_report_html_has_every_section_and_the_plots_embedded(first_fit):
    from omnijax.identify.html import SECTIONS

    page = _Page()
    page.feed(first_fit.files["report.html"].decode("utf-8"))
    page.close()
    assert page.open == []  # every element closed
    assert tuple(page.sections) == SECTIONS
    report = json.loads(first_fit.files["report.json"])
    estimates = {row[0]: row for row in page.rows["estimates"][1:]}
    assert set(estimates) == {p["name"] for p in report["parameters"]}
    mass = next(p for p in report["parameters"] if p["name"] == "mass")
    assert float(estimates["mass"][1]) == pytest.approx(mass["value"], rel=1e-7)
    low, high = (float(v) for v in estimates["mass"][3].split(" … "))  # the 95 % interval
    assert low == pytest.approx(mass["interval_95"][0], rel=1e-7) and high == pytest.approx(mass["interval_95"][1], rel=1e-7)
    assert float(estimates["mass"][5]) == mass["truth"]  # the truth column, as the sample has one
    assert "standard errors from so few" not in report["message"]  # the 15 s sample is long enough
    checks = page.rows["adequacy"][1:]
    assert len(checks) == len(report["adequacy"]) and all(row[-1] == "pass" for row in checks)
    # the 15 s sample is predicted 0.5, 1 and 2 s ahead (too short for 5 s), every channel
    runs = [a for a in report["adequacy"] if a["check"] == "free_run"]
    assert [row[0] for row in page.rows["free_run"][1:]] == [a["subject"] for a in runs]
    assert {a["subject"].split(" ", 1)[1] for a in runs} == {"0.5 s ahead", "1 s ahead", "2 s ahead"}
    assert float(page.rows["free_run"][1][2]) == pytest.approx(runs[0]["rms"], rel=1e-2)
    assert sorted(alt for alt, _ in page.images) == sorted(report["plots"])
    assert all(src.startswith("data:image/png;base64,iVBOR") for _, src in page.images)  # PNG magic, embedded
    assert "page:   " + str(first_fit.out / "report.html") in first_fit.stdout.splitlines()


# ---------------------------------------------------------------------------------------------
# One run's outputs, moved into place at the end
# ---------------------------------------------------------------------------------------------

def test_printed_and_listed_paths_are_the_final_ones(first_fit):
    out = first_fit.out
    report = json.loads((out / "report.json").read_text())
    assert len(report["plots"]) >= 4
    assert sorted(first_fit.files) == sorted(["report.json", "report.html", *report["plots"]])  # names relative to the folder
    assert f"report: {out / 'report.json'}" in first_fit.stdout.splitlines()
    plots_line = next(line for line in first_fit.stdout.splitlines() if line.startswith("plots:"))
    printed = [Path(p) for p in plots_line.removeprefix("plots:").strip().split(", ")]
    assert printed == [out / name for name in report["plots"]]
    assert all(p.is_file() for p in printed)
    assert f"{out / 'report.json'}" in first_fit.stderr.splitlines()[-1]  # the progress's last line
    assert ".tmp-" not in first_fit.stdout + first_fit.stderr
    assert REPLACED not in first_fit.stderr  # a new folder replaces nothing
    assert os.listdir(out.parent) == [out.name]  # no staging folder left beside it


def test_second_fit_without_plots_replaces_the_whole_folder(first_fit, tmp_path):
    """A real second fit, --no-plots --quiet, into the first fit's folder: the old PNGs go with
    the old report, and the replacement is said even under --quiet (it deleted files)."""
    out = tmp_path / "out"
    shutil.copytree(first_fit.out, out)
    code, stdout, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out, "--no-plots", "--quiet")
    assert code == 0, stderr
    assert sorted(os.listdir(out)) == ["report.html", "report.json"]
    report = json.loads((out / "report.json").read_text())
    assert report["plots"] == []
    assert (out / "report.json").read_bytes() != first_fit.files["report.json"]  # this run's timings
    assert stderr.splitlines().count(f"{REPLACED} {out}") == 1, stderr
    assert f"report: {out / 'report.json'}" in stdout.splitlines()
    assert os.listdir(tmp_path) == ["out"]


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, OSError])
@pytest.mark.parametrize("stage", ["plots", "report"])
def test_interrupt_while_writing_leaves_the_folder_as_it_was(first_fit, tmp_path, monkeypatch, canned,
                                                            stage, interrupt):
    """Ctrl-C (or a failure) while the plots or the report are written: the earlier run's folder
    is byte for byte what it was, and the staging folder is gone."""
    import omnijax.identify.plots as plots
    import omnijax.identify.report as reporting

    out = tmp_path / "out"
    shutil.copytree(first_fit.out, out)
    before = snapshot(out)
    given = []

    def write_plots(result, out_dir, **kwargs):
        given.append(Path(out_dir))
        (Path(out_dir) / "wheel_speeds.png").write_bytes(b"half a plot")
        raise interrupt("while writing plots")

    def write_report(report, path):
        given.append(Path(path).parent)
        Path(path).write_text('{"half": ')
        raise interrupt("while writing the report")

    if stage == "plots":
        monkeypatch.setattr(plots, "write_plots", write_plots)
    else:
        monkeypatch.setattr(reporting, "write_report", write_report)
    extra = ["--no-plots"] if stage == "report" else []
    if interrupt is KeyboardInterrupt:
        code, _, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out, *extra)
        assert code == 130, stderr
        assert REPLACED not in stderr
    else:
        with pytest.raises(OSError, match="while writing"):
            run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out, *extra)
    assert canned == [1]
    assert len(given) == 1 and given[0] != out and given[0].parent == out.parent  # a sibling staging folder
    assert snapshot(out) == before
    assert os.listdir(tmp_path) == ["out"]  # the staging folder removed


@pytest.mark.parametrize("mode", ["together", "sequential"])
def test_several_logs_each_get_their_folder(first_fit, tmp_path, canned, mode):
    """Two logs into one --out: one folder each by stem; --out's own files stay, an earlier run's
    folder for one stem is replaced (and said), the other folder is new."""
    other = tmp_path / "logs" / "second.mcap"
    other.parent.mkdir()
    shutil.copyfile(SHORT_LOG, other)
    results = tmp_path / "results"
    results.mkdir()
    (results / "README.txt").write_text("the user's own file\n")
    shutil.copytree(first_fit.out, results / STEM)
    extra = ["--sequential", "--no-plots"] if mode == "sequential" else []
    code, stdout, stderr = run_cli(SHORT_LOG, other, "--spec", SHORT_SPEC, "--out", results, "--json", *extra)
    assert code == 0, stderr
    assert canned == ([1, 1] if mode == "sequential" else [2])
    assert sorted(os.listdir(results)) == ["README.txt", STEM, "second"]
    assert (results / "README.txt").read_text() == "the user's own file\n"
    bodies = [json.loads(line) for line in stdout.splitlines()]
    assert [Path(b["log"]["path"]) for b in bodies] == [SHORT_LOG, other]
    for body, name in zip(bodies, [STEM, "second"], strict=True):
        folder = results / name
        on_disk = json.loads((folder / "report.json").read_text())
        assert on_disk["log"] == body["log"] and on_disk["plots"] == body["plots"]
        assert sorted(os.listdir(folder)) == sorted(["report.json", "report.html", *body["plots"]])
        first_plots = json.loads(first_fit.files["report.json"])["plots"]
        assert len(body["plots"]) == (0 if mode == "sequential" else len(first_plots))
    replaced = [line for line in stderr.splitlines() if line.startswith(REPLACED)]
    assert replaced == [f"{REPLACED} {results / STEM}"], stderr
    assert ".tmp-" not in stdout + stderr


def test_existing_empty_folder_is_written_in_place(tmp_path, canned):
    """An empty folder given as --out (a fresh mount, the current folder) is filled, not swapped
    for a new one: the same folder holds the report afterwards."""
    out = tmp_path / "empty"
    out.mkdir()
    inode = out.stat().st_ino
    code, _, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out, "--no-plots", "--quiet")
    assert code == 0, stderr
    assert sorted(os.listdir(out)) == ["report.html", "report.json"] and out.stat().st_ino == inode
    assert REPLACED not in stderr
    assert os.listdir(tmp_path) == ["empty"]


def test_fit_from_inside_its_output_folder_fills_it_in_place(first_fit, tmp_path, canned, monkeypatch):
    """``--out .`` from inside an earlier run's folder: that folder (the shell's current one)
    keeps its inode, and holds this run's outputs only."""
    out = tmp_path / "out"
    shutil.copytree(first_fit.out, out)
    inode = out.stat().st_ino
    monkeypatch.chdir(out)
    code, stdout, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", ".", "--no-plots", "--quiet")
    assert code == 0, stderr
    assert sorted(os.listdir(out)) == ["report.html", "report.json"] and out.stat().st_ino == inode  # no staging left
    assert json.loads((out / "report.json").read_text())["plots"] == []
    assert f"{REPLACED} ." in stderr.splitlines()
    assert f"report: {Path('.') / 'report.json'}" in stdout.splitlines()
    assert os.listdir(tmp_path) == ["out"]


def test_several_logs_with_a_foreign_folder_for_one_are_refused_before_any_work(tmp_path, no_work):
    other = tmp_path / "second.mcap"
    shutil.copyfile(SHORT_LOG, other)
    results = tmp_path / "results"
    (results / "second").mkdir(parents=True)
    (results / "second" / "notes.txt").write_text("mine\n")
    code, stdout, stderr = run_cli(SHORT_LOG, other, "--spec", SHORT_SPEC, "--out", results)
    assert code == 2, stderr
    errors = error_lines(stderr)
    assert len(errors) == 1 and stdout == "", stderr
    assert f"--out {results} (its folder {results / 'second'} for {other})" in errors[0], errors[0]
    assert "notes.txt" in errors[0] and "not empty" in errors[0]
    assert os.listdir(results) == ["second"] and os.listdir(results / "second") == ["notes.txt"]


def test_outputs_are_kept_when_the_folder_changes_during_the_run(tmp_path):
    """The last step finds the folder taken (here by a file): the error names the staging
    folder, which keeps this run's outputs; what took the place is left alone."""
    from omnijax.commands.fit import OutputFolder
    from omnijax.errors import InputError

    out = tmp_path / "out"
    folder = OutputFolder(out)
    staging = folder.open()
    assert staging.parent == tmp_path and staging.name.startswith("out.tmp-")
    (staging / "report.json").write_text("{}\n")
    out.write_text("someone else's\n")
    with pytest.raises(InputError, match="could not move") as caught:
        folder.commit()
    assert str(staging) in str(caught.value) and f"--out {out}" in str(caught.value)
    folder.discard()  # after a failed commit, nothing to discard: the outputs stay
    assert (staging / "report.json").read_text() == "{}\n"
    assert out.read_text() == "someone else's\n"


def test_mcap_out_writes_the_fit_on_the_logs_clock(first_fit, tmp_path, canned):
    """--mcap-out: fit.mcap beside the report, read back with the mcap library: the model and
    residual channels stamped as the log is, the parameters as metadata, the report attached."""
    from mcap.reader import make_reader

    from omnijax.logs import read_log

    out = tmp_path / "with_mcap"
    code, stdout, stderr = run_cli(SHORT_LOG, "--spec", SHORT_SPEC, "--out", out, "--no-plots", "--quiet",
                                   "--mcap-out")
    assert code == 0, stderr
    assert sorted(os.listdir(out)) == ["fit.mcap", "report.html", "report.json"]
    assert f"mcap:   {out / 'fit.mcap'}" in stdout.splitlines()
    log = read_log(SHORT_LOG)
    series = first_fit.result.series
    with open(out / "fit.mcap", "rb") as f:
        reader = make_reader(f)
        by_topic: dict = {}
        for _, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    speeds = by_topic["/omnijax/wheel_speed"]
    assert len(speeds) == len(log.joints.time)
    # the log's own stamps: the wheel messages carry the joint stamps
    stamps = np.array([ns for ns, _ in speeds])
    np.testing.assert_array_equal(stamps, log.time_origin_ns + np.round(log.joints.time * 1e9).astype(np.int64))
    k = len(speeds) // 2
    np.testing.assert_allclose(speeds[k][1]["measured"], series["wheel_speed_measured"][k], rtol=1e-15)
    np.testing.assert_allclose(speeds[k][1]["model"], series["wheel_speed_model"][k], rtol=1e-15)
    assert speeds[k][1]["joint_names"] == list(log.joints.names)
    assert "/omnijax/wheel_torque" in by_topic
    for s in first_fit.result.residuals:
        rows = by_topic[f"/omnijax/residual/{s.name}"]
        assert len(rows) == s.count // len(rows[0][1]["values"]) and rows[0][1]["unit"] == s.unit
    report = json.loads(attachments["report.json"])
    mass = json.loads(metadata["omnijax.fit"]["mass"])
    assert mass["value"] == pytest.approx(first_fit.result.estimate("mass"), rel=1e-15)
    assert mass["unit"] == "kg" and report["converged"] is True
