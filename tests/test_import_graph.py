"""The package's import graph (scripts/import_graph.py): no cycle, no arrow back up the pipeline."""

from pathlib import Path

from conftest import load_script

ROOT = Path(__file__).resolve().parent.parent
ig = load_script("import_graph")


def test_the_package_has_no_cycle_and_no_back_arrow():
    graph = ig.collect(ROOT / "cranebench")
    assert ig.cycles({m: g["module"] for m, g in graph.items()}) == []
    assert ig.back_arrows(graph) == []
    assert ig.report_violations(graph) == []


def test_the_checks_catch_a_cycle_a_back_arrow_and_a_report_that_simulates(tmp_path):
    pkg = tmp_path / "cranebench"
    pkg.mkdir()
    for name, source in {
        "__init__.py": "",
        "model.py": "from cranebench import env\n",  # model -> env: back up the pipeline
        "env.py": "import cranebench.model\nfrom . import physics\n",
        "physics.py": "from .model import X\n",  # physics -> model -> env -> physics: a cycle
        "helper.py": "from cranebench.policies import resolve\n",
        "policies.py": "",
        "report.py": "from typing import TYPE_CHECKING\nimport cranebench.helper\nif TYPE_CHECKING:\n"
                     "    from cranebench import env\ndef f():\n    from cranebench.evaluation import run\n",
        "evaluation.py": "",
    }.items():
        (pkg / name).write_text(source)
    graph = ig.collect(pkg)
    assert graph["env"]["module"] == {"model", "physics"} and graph["report"]["type"] == {"env"}
    assert ig.cycles({m: g["module"] for m, g in graph.items()}) == [["env", "model", "physics"]]
    assert "model -> env (module level)" in ig.back_arrows(graph)
    assert ig.report_violations(graph) == ["report -> helper -> policies (module level, through helper)",
                                           "report -> evaluation (lazy)"]
    assert ig.main(["import_graph", str(pkg)]) == 1
