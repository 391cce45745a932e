"""tdlm-analyze on a sweep with damaged runs: each damaged file is named in one line, its run is
listed as skipped in index.md, and the intact run is still analysed.

One tiny finished run is copied five times; four copies are then damaged as a copy, a sync or a
full disk would leave them: overlaps.npz and run.json truncated, metrics.csv cut in its last row,
and metrics.csv cut at a line break (which only the run's own summary, finished at MD step 150,
gives away).
"""

from __future__ import annotations

import shutil

from conftest import compose
from run_outputs import ARGS
from tdlm_lightning.analysis.cli import main
from tdlm_lightning.run import build_run, execute


def _cut(path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_damaged_runs_are_named_and_skipped_and_the_intact_one_is_analysed(tmp_path, capsys):
    finished = tmp_path / "finished"
    execute(build_run(compose(ARGS), finished))
    sweep = tmp_path / "sweep"
    for i in range(5):
        shutil.copytree(finished, sweep / f"job{i}")
    _cut(sweep / "job1" / "overlaps.npz", 0.6)
    _cut(sweep / "job2" / "run.json", 0.5)
    metrics = (sweep / "job3" / "metrics.csv").read_text()
    (sweep / "job3" / "metrics.csv").write_text(metrics[: metrics.rstrip("\n").rfind(",")])  # the last row cut
    lines = metrics.splitlines(keepends=True)
    (sweep / "job4" / "metrics.csv").write_text("".join(lines[: len(lines) * 3 // 5]))  # whole rows lost
    capsys.readouterr()
    assert main([str(sweep), "--out", str(tmp_path / "analysis")]) == 0
    printed = capsys.readouterr().out
    expected = {"run01 (`job1`)": "overlaps.npz: not a complete npz archive (BadZipFile",
                "run02 (`job2`)": "run.json: does not parse (JSONDecodeError",
                "run03 (`job3`)": "metrics.csv: cut short (its last line has no line break)",
                "run04 (`job4`)": "metrics.csv: ends at MD step"}
    index = (tmp_path / "analysis" / "index.md").read_text()
    for run, problem in expected.items():
        line = next(line for line in printed.splitlines() if f"skipped {run}" in line)
        assert f"damaged input, {problem}" in line, line
        assert f"- {run}: damaged input, {problem}" in index
    made = {p.name for p in (tmp_path / "analysis").iterdir()}
    assert "pq_run00.png" in made and not any(name.startswith(("pq_run01", "pq_run03")) for name in made)
