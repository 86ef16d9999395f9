"""docs/results.md and the README's headline table are generated from results/*.jsonl.

The first test is the guard: the committed page (and every README block) must be what
``scripts/results.py`` renders from the committed results files. The others run the real
writer (``benchmarks/results_file.py``) and renderer on files in a temporary folder.
"""

import argparse
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


results = load("results_page", ROOT / "scripts" / "results.py")
results_file = load("results_file", ROOT / "benchmarks" / "results_file.py")


def test_committed_page_is_current():
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "results.py"), "--check"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--points", type=int, default=65536)
    p.add_argument("--work", default="out/x")
    return p


ENCODING = {"points": 1024, "threads": 1, "compiled_ms": 1.25, "reference_ms": 40.0, "speedup": 32.0}


@pytest.fixture
def files(tmp_path, monkeypatch):
    monkeypatch.setenv("NIS_SLAM_RESULTS_DIR", str(tmp_path / "results"))
    readme = tmp_path / "README.md"
    readme.write_text("# title\n\n<!-- results:begin -->\nold\n<!-- results:end -->\n\nafter\n")
    args = ["--results-dir", str(tmp_path / "results"), "--page", str(tmp_path / "docs" / "results.md"),
            "--readme", str(readme)]
    return tmp_path, readme, args


def test_record_fields_and_label(files):
    tmp, _, _ = files
    p = parser()
    path = results_file.record_result("encoding", ENCODING, p, p.parse_args(["--work", "elsewhere"]))
    path = results_file.record_result("encoding", ENCODING, p, p.parse_args(["--points", "1024"]), lab=["tiny"])
    assert path == tmp / "results" / "encoding.jsonl"
    first, second = (json.loads(line) for line in path.read_text().splitlines())
    assert first["config"] == "defaults" and first["label"] == "default" and first["lab_reasons"] == []
    assert second["config"] == "--points 1024" and second["label"] == "lab"
    assert second["lab_reasons"] == ["tiny", "non-default arguments"]
    assert second["figures"] == ENCODING and second["args"] == {"points": 1024, "work": "out/x"}
    assert second["machine"]["cores"] >= 1 and len(second["machine"]["load_average"]) == 3
    assert second["date"].endswith("Z") and len(second["date"]) == 20
    assert not list((tmp / "results").glob(".*.tmp"))  # the temporary file was renamed over


def test_check_fails_until_regenerated(files):
    tmp, readme, args = files
    p = parser()
    results_file.record_result("encoding", ENCODING, p, p.parse_args([]))
    assert results.main(args + ["--check"]) == 1  # no page yet, README block old
    assert results.main(args) == 0
    assert results.main(args + ["--check"]) == 0
    page = (tmp / "docs" / "results.md").read_text()
    assert "1.2 ms compiled vs 40 ms reference (32.0x)" in readme.read_text()
    assert readme.read_text().endswith("<!-- results:end -->\n\nafter\n") and "old" not in readme.read_text()
    assert "| `defaults` | default |" in page

    results_file.record_result("encoding", dict(ENCODING, compiled_ms=2.5), p, p.parse_args([]))
    assert results.main(args + ["--check"]) == 1  # a new record makes the page stale
    assert results.main(args) == 0
    page = (tmp / "docs" / "results.md").read_text()
    assert "| 2.5 |" in page and "| 1.2 |" not in page  # newest record per config
    assert "1 older record(s)" in page


def test_plots_are_named_by_their_figures(files):
    tmp, _, args = files
    p = parser()
    figures = {f"miou_{k}": 0.5 + 0.05 * i for i, (k, _) in enumerate(results.SEMANTIC_ROWS)} | {"input": "x"}
    results_file.record_result("semantic_slam", figures, p, p.parse_args([]))
    assert results.main(args) == 0
    pngs = list((tmp / "docs" / "results_plots").glob("*.png"))
    assert len(pngs) == 1 and pngs[0].read_bytes()[:4] == b"\x89PNG"
    assert pngs[0].name in (tmp / "docs" / "results.md").read_text()
    pngs[0].unlink()
    assert results.main(args + ["--check"]) == 1  # a missing plot is stale
    results_file.record_result("semantic_slam", dict(figures, miou_2d=0.1), p, p.parse_args([]))
    assert results.main(args) == 0
    assert [q.name for q in (tmp / "docs" / "results_plots").glob("*.png")] != [pngs[0].name]  # new data, new name


def test_bad_results_file_is_a_clear_error(files, capsys):
    tmp, _, args = files
    (tmp / "results").mkdir()
    (tmp / "results" / "encoding.jsonl").write_text('{"bench": "encoding"}\n')
    assert results.main(args + ["--check"]) == 2
    assert "encoding.jsonl:1: not a results record" in capsys.readouterr().err


def test_headline_prefers_default_then_the_benchmarks_own_command(files):
    """Newest default record first; with none, the newest run of the benchmark's own command
    (lab for a reduction it makes itself) over a newer run with other arguments."""
    tmp, _, _ = files
    p = parser()
    results_file.record_result("encoding", dict(ENCODING, compiled_ms=3.0), p, p.parse_args([]), lab=["small"])
    results_file.record_result("encoding", dict(ENCODING, compiled_ms=4.0), p, p.parse_args(["--points", "8"]))
    recs = results.load_records(tmp / "results")["encoding"]
    assert [r.label for r in recs] == ["lab", "lab"]
    assert results.headline_record(recs).figures["compiled_ms"] == 3.0
    results_file.record_result("encoding", dict(ENCODING, compiled_ms=5.0), p, p.parse_args([]))
    results_file.record_result("encoding", dict(ENCODING, compiled_ms=6.0), p, p.parse_args([]), lab=["small"])
    recs = results.load_records(tmp / "results")["encoding"]
    assert results.headline_record(recs).figures["compiled_ms"] == 5.0
