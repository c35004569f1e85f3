"""Every Python block of the README and of docs/*.md runs, as printed, so the examples cannot rot.
The dataset the examples open (runs/demo/dataset.zarr, run.zarr) is a small one made here."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks():
    for doc in DOCS:
        text = doc.read_text()
        for match in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
            line = text[: match.start()].count("\n") + 1
            yield pytest.param(match.group(1), id=f"{doc.name}:{line}")


def test_the_docs_have_python_blocks():
    assert len(list(blocks())) >= 4  # the README's API, datasets and cascade examples, the format's


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    from warp_dmpc.jobs.generate import GenerateConfig, generate

    path = tmp_path_factory.mktemp("readme")
    for out in (path / "run.zarr", path / "runs" / "demo" / "dataset.zarr"):
        generate(GenerateConfig(robot="planar2", scenarios="a", episodes=4, max_duration=0.2), out)  # the examples read episode 3
    return path


@pytest.mark.slow
@pytest.mark.parametrize("code", list(blocks()))
def test_python_block_runs(code, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    exec(compile(code, "<doc block>", "exec"), {"__name__": "__doc_block__"})


def test_the_readmes_result_tables_are_the_committed_results():
    """Every result table of the README marked `<!-- results: ... -->` is what
    scripts/results_tables.py makes from the committed result files (docs/results/*.json): a
    rerun that changes a figure fails here until `python scripts/results_tables.py --write`."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("results_tables", ROOT / "scripts" / "results_tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    found = list(tables.readme_tables((ROOT / "README.md").read_text()))
    assert {w for w, *_ in found} >= {"mpc", "bench", "sweep", "evaluate", "constraints"}
    for which, args, in_readme, from_results in found:
        assert in_readme == from_results, f"README table {which} {' '.join(args)} differs from its results"
