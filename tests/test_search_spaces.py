"""manifests/search_spaces.json holds the study's Tables 9-10, row for row."""

import re
from pathlib import Path

from jumpstart_zoo import search_spaces
from jumpstart_zoo.manifest.schema import hp_column, schema

REFERENCE = Path(__file__).resolve().parents[1] / "manifests" / "reference" / "search_spaces.md"
ALGO = {"BC": "bc", "BCP": "bcp", "BCQ": "bcq", "CQL": "cql", "DT": "dt", "IQL": "iql",
        "ReBRAC": "rebrac", "ACT": "act", "VQ-BeT": "vqbet", "Diffusion": "diffusion"}


def _reference_rows():
    section = None
    rows = {"continuous": [], "discrete": []}
    for line in REFERENCE.read_text().splitlines():
        if line.startswith("## Continuous"):
            section = "continuous"
        elif line.startswith("## Discrete"):
            section = "discrete"
        elif section and line.startswith("|") and not line.startswith("|---") and "Algorithm" not in line:
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[section].append(cells)
    return rows


def _parse(rng):
    """Reference range text → (dist, low, high) or ("categorical", choices)."""
    rng = rng.strip().removesuffix(" each")
    m = re.fullmatch(r"(LogU|U|Int)\[([-0-9.e]+),\s*([-0-9.e]+)\]", rng)
    if m:
        dist = {"LogU": "loguniform", "U": "uniform", "Int": "int"}[m.group(1)]
        return dist, float(m.group(2)), float(m.group(3))
    m = re.fullmatch(r"\{([^}]*)\}(\s*x\d)?", rng)
    assert m, rng
    choices = [c.strip() for c in m.group(1).split(",")]
    return ("categorical", [int(c) if c.lstrip("-").isdigit() else c for c in choices])


def _ours(p):
    if p["dist"] == "categorical":
        return ("categorical", p["choices"])
    return p["dist"], float(p["low"]), float(p["high"])


def test_every_reference_row_is_in_the_data_file():
    ref = _reference_rows()
    for space, rows in ref.items():
        for algo_name, label, rng in rows:
            algo = ALGO[algo_name]
            if label.startswith("(all of BC)"):
                bc = {p["name"] for p in search_spaces.params("bc", space)}
                assert bc <= {p["name"] for p in search_spaces.params(algo, space)}
                label = "train percentile"
            if label.startswith("(as continuous DT)"):
                assert search_spaces.params("dt", space) == search_spaces.params("dt", "continuous")
                continue
            params = search_spaces.params(algo, space)
            labels = [lab.strip() for lab in label.split(",")]
            for lab in labels:
                matches = [p for p in params if p["label"] == lab]
                assert len(matches) == 1, (algo, space, lab)
                p = matches[0]
                assert _ours(p) == _parse(rng), (algo, space, lab)


def test_every_parameter_has_a_typed_manifest_column():
    names = set(schema().names)
    for algo, params in search_spaces.typed_params().items():
        for param in params:
            assert hp_column(algo, param) in names


def test_budgets():
    b = search_spaces.load()["budgets"]
    assert b["continuous"]["iql"]["gradient_steps"] == 500_000
    assert b["discrete"]["cql"]["gradient_steps"] == 250_000
    assert b["continuous"]["bc"]["epochs"] == 50 and b["continuous"]["vqbet"]["epochs"] == 300
