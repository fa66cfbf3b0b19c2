"""The README's and benchmarks/README.md's results blocks render from the committed JSON."""

import json

from benchmarks import report


def test_both_blocks_render_from_the_results(tmp_path, monkeypatch):
    readme, details = tmp_path / "README.md", tmp_path / "BENCH.md"
    for path in (readme, details):
        path.write_text(f"before\n{report.START}\nSTALE-BLOCK\n{report.END}\nafter\n")
    monkeypatch.setattr(report, "README", readme)
    monkeypatch.setattr(report, "BENCH_README", details)
    report.main()
    top, rest = readme.read_text(), details.read_text()
    assert top.startswith("before\n") and top.endswith("after\n") and "STALE-BLOCK" not in top
    shipped = json.loads((report.RESULTS / "shipped_policies.json").read_text())["shipped"]["PickObject-v0"]
    row = f"| `PickObject-v0` | FM-MA (base + ee) | {100 * shipped['held_out_success']:.0f} % | {shipped['n_episodes']} |"
    assert row in top
    assert "BC on OpenCabinetDrawer-v0 with the recommended recipe" in top  # the headline tables stay on top
    assert "policy compute (" in rest and "policy compute (" not in top  # the long tables moved
    assert "BC recipe on PickObject-v0" in rest and "BC recipe on PickObject-v0" not in top
