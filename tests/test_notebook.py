"""The notebooks run top to bottom through the public API, render their figures inline and print what they
compute; the assertions check those numbers' properties (not timings)."""

import ast
import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _execute(name: str, tmp_path: Path) -> tuple[nbformat.NotebookNode, str, int]:
    """Run notebooks/<name> in a fresh kernel whose working folder is tmp_path; (notebook, printed text, number
    of PNG figures displayed). A cell that raises fails the test with the cell's error."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    pngs = sum("image/png" in o.get("data", {}) for o in outputs
               if o.get("output_type") in ("display_data", "execute_result"))
    return nb, text, pngs


def _value(text: str, label: str):
    """The Python literal printed after `label` on its line."""
    m = re.search(re.escape(label) + r"\s*(.+)", text)
    assert m, f"the notebook printed no {label!r}"
    return ast.literal_eval(m.group(1).strip())


def _source(nb) -> str:
    return "\n".join(c.source for c in nb.cells if c.cell_type == "code")


def _uses_public_api_only(nb) -> None:
    """No private names (a leading underscore after a dot or in an import) and no hand-built graph structures."""
    src = _source(nb)
    assert not re.search(r"(\.|import\s+|,\s*)_[a-zA-Z]", src), "a notebook uses a private name"
    assert "TransitionGraph" not in src and "np.repeat" not in src


def test_quickstart_notebook(tmp_path):
    nb, text, pngs = _execute("quickstart.ipynb", tmp_path)
    _uses_public_api_only(nb)
    nodes, clusters, skills = (_value(text, f"{k} per seed:") for k in ("graph nodes", "clusters", "skills"))
    assert len(nodes) == len(clusters) == len(skills) == 3
    assert max(clusters) >= 2 and sum(skills) >= 2  # the paper's values find clusters and skills at this budget
    assert all(k % 2 == 0 for k in skills)  # a pair of adjacent clusters makes two skills (one each way)
    pairs = _value(text, "skills (source cluster, target cluster) of seed 0:")
    assert len(pairs) == skills[0] and all(a != b for a, b in pairs)
    m = re.search(r"success ratio: last bin ([\d.]+|nan), second half pooled ([\d.]+|nan)", text)
    assert m and all(v == "nan" or 0.0 <= float(v) <= 1.0 for v in m.groups())
    assert "reopened: Results" in text and "same skills: True" in text
    for name in ("skills", "flat"):
        m = re.search(rf"{name}: mean steps per episode (\d+), solved share ([\d.]+)", text)
        assert m and 1 <= int(m.group(1)) <= 10_000 and 0.0 <= float(m.group(2)) <= 1.0
    assert pngs == 4  # the graph, success, explore and task figures, each displayed once
    assert (tmp_path / "results" / "notebooks" / "development").is_dir()


def test_octopus_notebook(tmp_path):
    nb, text, pngs = _execute("octopus.ipynb", tmp_path)
    _uses_public_api_only(nb)
    tip = _value(text, "tip (x, y) after 60 steps:")
    assert len(tip) == 2 and tip != [12.0, 1.0]  # the random actions moved the arm's tip from rest
    n_nodes, n_clusters, n_skills = (int(x) for x in re.search(
        r"graph nodes: (\d+)\s+clusters: (\d+)\s+skills: (\d+)", text).groups())
    assert n_nodes >= 2 * 10 and n_clusters >= 2 and n_skills >= 1  # two clusters of >= 10 nodes make skills
    pairs = _value(text, "skills (source cluster, target cluster):")
    assert len(pairs) == n_skills
    m = re.search(r"skill (\d+): cluster (-?\d+) -> (-?\d+), (\d+) steps, (success|failure|interrupted)", text)
    assert m and [int(m.group(2)), int(m.group(3))] in pairs and 1 <= int(m.group(4)) <= 10
    assert pngs == 3  # the random rollout, the clusters, the skill execution


@pytest.mark.parametrize("name", ["quickstart.ipynb", "octopus.ipynb"])
def test_notebooks_are_saved_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in nb.cells if c.cell_type == "code")
