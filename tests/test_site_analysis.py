"""The site's analyses and plots: subsets and Kendall's τ, the recommender, SVG figures, MCAP logs.

The zoo and the client are test_site's fixtures (a module-scoped instance for this module);
evaluation rows with crafted MCAP paths are added to this module's copy only.
"""

import hashlib
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import CONTINUOUS, DISCRETE
from test_site import REPS, SCRIPT, client, zoo  # noqa: F401 - fixtures

SVG = "{http://www.w3.org/2000/svg}"
SUBSET = ["antmaze-umaze", "hopper-medium", "walker2d-medium", "halfcheetah-expert"]


def _markers(svg: bytes, gid_prefix: str) -> dict[str, int]:
    """``{group id: number of <use> markers}`` of the groups whose id starts with ``gid_prefix``."""
    root = ET.fromstring(svg)
    return {g.get("id"): sum(1 for _ in g.iter(f"{SVG}use"))
            for g in root.iter(f"{SVG}g") if (g.get("id") or "").startswith(gid_prefix)}


def _svg_ok(r) -> bytes:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("image/svg+xml")
    assert "default-src 'none'" in r.headers["content-security-policy"]
    ET.fromstring(r.content)  # well-formed XML
    assert b"<script" not in r.content.lower()
    return r.content


# ---------------------------------------------------------------- subsets
def test_subset_tau_and_leaderboard_are_the_librarys(client):  # noqa: F811
    from jumpstart_zoo.analysis.leaderboard import leaderboard
    from jumpstart_zoo.analysis.metrics import iqm, kendall_tau, optimality_gap
    from jumpstart_zoo.analysis.scores import PAPER, read_scores
    from jumpstart_zoo.analysis.subsets import score_matrix

    got = client.get("/api/analyze/subset", params={"source": "paper", "datasets": SUBSET}).json()
    paper = read_scores(PAPER)
    x, names, algos = score_matrix(paper)
    rows = [names.index(d) for d in SUBSET]
    full = {a: iqm(x[:, j]) for j, a in enumerate(algos)}
    sub = {a: iqm(x[rows, j]) for j, a in enumerate(algos)}
    full_og = {a: -optimality_gap(x[:, j]) for j, a in enumerate(algos)}
    sub_og = {a: -optimality_gap(x[rows, j]) for j, a in enumerate(algos)}
    assert got["tau_iqm"] == pytest.approx(kendall_tau(full, sub))
    assert got["tau_og"] == pytest.approx(kendall_tau(full_og, sub_og))
    assert -1 <= got["tau_iqm"] < 1  # this subset reorders the suite
    assert got["datasets"] == sorted(SUBSET) and got["suite_size"] == 57 and got["n_datasets"] == 4
    want = leaderboard(paper[paper["dataset"].isin(SUBSET)], np.random.default_rng(0), by=None, reps=REPS)
    by_algo = {r["algorithm"]: r for r in got["leaderboard"]}
    for r in want.to_dict(orient="records"):
        g = by_algo[r["algorithm"]]
        assert (g["iqm"], g["iqm_low"], g["iqm_high"], g["og_low"]) == \
            pytest.approx((r["iqm"], r["iqm_low"], r["iqm_high"], r["og_low"]))
        assert g["full_iqm"] == pytest.approx(full[r["algorithm"]])
    assert got["winner_iqm"] == max(sub, key=sub.get) and got["full_winner_iqm"] == max(full, key=full.get)
    everything = client.get("/api/analyze/subset", params={"datasets": names}).json()
    assert everything["tau_iqm"] == 1.0 and everything["tau_og"] == 1.0  # the full suite is itself
    page = client.get("/analyze", params={"form": "subset", "source": "paper", "datasets": SUBSET})
    assert page.status_code == 200 and f"{got['tau_iqm']:.3f}" in page.text
    assert 'value="hopper-medium" checked' in page.text and 'value="hopper-expert">' in page.text
    svg = _svg_ok(client.get(got["plot"]))
    assert len(svg) > 1000


@pytest.mark.parametrize("query, words", [
    ({"datasets": ["hopper-medium", "nope"]}, ["invalid datasets 'nope'", "valid: "]),
    ({"datasets": ["hopper-mediun", "walker2d-medium"]}, ["did you mean 'hopper-medium'"]),
    ({}, ["invalid datasets", "at least 2"]),
    ({"datasets": ["", ""]}, ["at least 2"]),
    ({"datasets": ["hopper-medium"]}, ["invalid datasets 'hopper-medium'", "at least 2"]),
    ({"datasets": ["hopper-medium"] * 201}, ["201 values", "at most 200"]),
    ({"datasets": [f"demo-{SCRIPT}", "hopper-medium"]}, ["invalid datasets"]),
    ({"source": "both", "datasets": SUBSET}, ["invalid source 'both'", "paper, zoo"]),
    ({"source": "zoo", "datasets": [CONTINUOUS, DISCRETE]}, ["fewer than 2 algorithms", "(bc)"]),
])
def test_bad_subsets_get_one_clear_422(client, query, words):  # noqa: F811
    r = client.get("/api/analyze/subset", params=query)
    assert r.status_code == 422, r.text
    message = r.json()["error"]["message"]
    assert r.json()["error"]["type"] == "InvalidQuery"
    for w in words:
        assert w in message, message
    page = client.get("/analyze", params={"form": "subset", **query})
    assert page.status_code == 422 and "<script" not in page.text.lower()
    assert client.get("/plots/analyze/subset.svg", params=query).status_code == 422


def test_the_analyze_page_shows_both_forms(client):  # noqa: F811
    page = client.get("/analyze")
    assert page.status_code == 200
    assert 'name="datasets" value="antmaze-umaze"' in page.text  # paper suite checkboxes
    assert "Not available: invalid source &#39;zoo&#39;" in page.text  # this zoo's suite is incomplete
    assert 'name="form" value="recommend"' in page.text and "Published (paper" in page.text
    assert "<script" not in page.text.lower()
    assert client.get("/analyze?form=other").status_code == 422


# ---------------------------------------------------------------- the recommender
def test_recommender_gives_the_librarys_top3_with_confidence(client):  # noqa: F811
    import pandas as pd

    from jumpstart_zoo.analysis.features import dataset_features, features_table
    from jumpstart_zoo.analysis.recommender import recommend
    from jumpstart_zoo.analysis.scores import PAPER, read_scores

    form = {"dataset": "hopper-medium", "obs_dim": "17", "action_dim": "6", "variant": "expert"}
    got = client.get("/api/analyze/recommend", params=form).json()
    assert got["method"] == "ensemble" and got["trained_on"] == 56 and len(got["top3"]) == 3
    assert all(0 <= t["confidence"] <= 1 for t in got["top3"])
    assert got["features"]["obs_dim"] == 17 and got["features"]["variant"] == "expert"
    assert got["features"]["collection"] == "MuJoCo"  # absent: the catalog's value
    paper = read_scores(PAPER)
    train = sorted(d for d in paper["dataset"].unique() if d != "hopper-medium")
    query = {**dataset_features("hopper-medium", use_minari=False), "obs_dim": 17.0, "action_dim": 6.0,
             "variant": "expert"}
    feats = pd.concat([features_table(train, use_minari=False), pd.DataFrame([query])], ignore_index=True)
    rec = recommend(paper, "hopper-medium", features=feats, seed=0)
    assert [(t["algorithm"], t["predicted_score"], t["confidence"]) for t in got["top3"]] == \
        [(a, pytest.approx(s), pytest.approx(c)) for a, s, c in rec.top3]
    assert got["known_fraction"] == pytest.approx(rec.known_fraction)
    # every feature unknown: the global leaderboard, stated as such
    blank = {"dataset": "hopper-medium", **{k: "" for k in got["features"] if k not in ("dataset", "family")}}
    fallback = client.get("/api/analyze/recommend", params=blank).json()
    assert fallback["method"] == "global_leaderboard" and fallback["known_fraction"] < 0.35
    assert [t["confidence"] for t in fallback["top3"]] == [1.0] * 3 and "features are known" in fallback["reason"]
    page = client.get("/analyze", params={"form": "recommend", **form})
    assert page.status_code == 200 and "Top 3 for hopper-medium" in page.text
    assert got["top3"][0]["algorithm"] in page.text and 'name="obs_dim" inputmode="decimal" value="17.0"' in page.text


@pytest.mark.parametrize("field, value, words", [
    ("obs_dim", "nan", ["invalid obs_dim 'nan'", "finite"]),
    ("return_mean", "inf", ["invalid return_mean", "finite"]),
    ("reward_sparsity", "1.5", ["invalid reward_sparsity '1.5'", "0 <= reward_sparsity <= 1"]),
    ("obs_dim", "0", ["invalid obs_dim", "1 <= obs_dim"]),
    ("total_steps", "2.5", ["invalid total_steps", "whole number"]),
    ("episode_len_mean", "abc", ["invalid episode_len_mean 'abc'", "expected a number"]),
    ("obs_dim", "9" * 500, ["invalid obs_dim", "longer than 64"]),
    ("domain", "Nope", ["invalid domain 'Nope'", "valid: Adroit, AntMaze"]),
    ("collection", "mujoco", ["did you mean 'MuJoCo'"]),
    ("action_space", SCRIPT, ["invalid action_space", "continuous, discrete"]),
    ("dataset", "hopper-mediun", ["invalid dataset 'hopper-mediun'", "did you mean 'hopper-medium'"]),
    ("source", "zoo", ["invalid source 'zoo'", "fewer than 2 algorithms"]),
])
def test_bad_features_get_one_clear_422(client, field, value, words):  # noqa: F811
    r = client.get("/api/analyze/recommend", params={"dataset": "hopper-medium", field: value})
    assert r.status_code == 422, r.text
    message = r.json()["error"]["message"]
    for w in words:
        assert w in message, message
    page = client.get("/analyze", params={"form": "recommend", "dataset": "hopper-medium", field: value})
    assert page.status_code == 422 and "<script" not in page.text.lower()


def test_recommender_input_rules(client):  # noqa: F811
    r = client.get("/api/analyze/recommend?dataset=hopper-medium&return_min=5&return_max=1")
    assert r.status_code == 422 and "return_min <= return_mean <= return_max" in r.json()["error"]["message"]
    r = client.get("/api/analyze/recommend?dataset=hopper-medium&obs_dim=3&obs_dim=4")
    assert r.status_code == 422 and "give each feature once" in r.json()["error"]["message"]
    assert client.get("/api/analyze/recommend").status_code == 422  # dataset is required


# ---------------------------------------------------------------- dataset plots and CI
def test_dataset_page_plots_every_trial_and_shows_the_ci(client):  # noqa: F811
    from jumpstart_zoo.analysis.metrics import stratified_bootstrap_ci

    data = client.get(f"/api/datasets/{CONTINUOUS}").json()
    algos = {a["algorithm"]: a for a in data["algorithms"]}
    bc = algos["bc"]
    assert bc["score_ci"]["score"] == pytest.approx(bc["dataset_score"])
    assert bc["score_ci"]["low"] <= bc["dataset_score"] <= bc["score_ci"]["high"]
    trials = [0.2, 0.9, 0.5, 0.7, 0.05]

    def top_quarter(x):
        s = np.sort(np.ravel(x))[::-1]  # the bootstrap hands a (1, n) block
        return float(s[:max(1, math.ceil(0.25 * s.size))].mean())

    want = stratified_bootstrap_ci(np.array(sorted(trials)), top_quarter, np.random.default_rng(0), reps=REPS)
    assert (bc["score_ci"]["score"], bc["score_ci"]["low"], bc["score_ci"]["high"]) == pytest.approx(want)
    svg = _svg_ok(client.get(data["trials_plot"]))
    assert _markers(svg, "trials-") == {"trials-bc": 5, "trials-iql": 2}  # one marker per evaluated trial
    page = client.get(f"/datasets/{CONTINUOUS}")
    assert f'src="{data["trials_plot"]}"' in page.text and "95% CI" in page.text
    assert _markers(_svg_ok(client.get(f"/plots/datasets/{DISCRETE}/trials.svg")), "trials-") == {"trials-bc": 2}
    r = client.get("/plots/datasets/hopper-medium/trials.svg")  # a catalog dataset without policies
    assert r.status_code == 404 and "no evaluated sweep trial" in r.json()["error"]["message"]
    assert client.get("/plots/datasets/hopper-mediun/trials.svg").status_code == 404


# ---------------------------------------------------------------- evaluations, returns, MCAP logs
@pytest.fixture(scope="module")
def logs(zoo, tmp_path_factory):  # noqa: F811
    """Evaluations of bc/<pendulum>/trial-0 whose rows name MCAP logs inside and outside the zoo."""
    from mcap.writer import Writer

    from jumpstart_zoo.manifest.evaluations import record_evaluations

    def write_mcap(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="", library="jumpstart-test")
            schema = w.register_schema(name="step", encoding="jsonschema", data=b"{}")
            channel = w.register_channel(topic="/step", message_encoding="json", schema_id=schema)
            w.add_message(channel_id=channel, log_time=1, data=b'{"r": 1}', publish_time=1)
            w.finish()
        return path

    inside = write_mcap(zoo / "audit" / "bc-study.mcap")
    outside = write_mcap(zoo.parent / "outside.mcap")  # a real log, next to the zoo
    (zoo / "audit" / "link.mcap").symlink_to(outside)
    pid = f"bc/{CONTINUOUS}/trial-0"
    paths = {"p-inside": "audit/bc-study.mcap", "p-inside-abs": str(inside),
             "p-passwd": "/etc/passwd", "p-outside-abs": str(outside), "p-dotdot": "../outside.mcap",
             "p-dotdot-deep": "audit/../../outside.mcap", "p-symlink": "audit/link.mcap",
             "p-missing": "audit/none.mcap", SCRIPT: SCRIPT + ".mcap"}
    rows = []
    for i, (protocol, path) in enumerate(paths.items()):
        n = 2 + i
        rows.append({"policy_id": pid, "protocol_id": protocol, "protocol": json.dumps({"name": protocol}),
                     "normalized_score": 0.1 * i, "return_mean": float(i), "return_std": 0.5, "n_episodes": n,
                     "returns": [float(i + k) for k in range(n)], "lengths": [10] * n,
                     "seeds": list(range(n)), "env_id": SCRIPT if protocol == SCRIPT else "InvertedPendulum-v5",
                     "mcap_path": path})
    record_evaluations(zoo, rows)
    return {"pid": pid, "paths": paths, "inside": inside, "outside": outside}


def test_returns_plot_has_one_marker_per_episode(client, logs):  # noqa: F811
    pid = f"iql/{CONTINUOUS}/trial-1"
    data = client.get(f"/api/policies/{pid}").json()
    plots = {e["protocol_id"]: e["returns_plot"] for e in data["evaluations"]}
    assert set(plots) == {"p-study", "p-legacy"}
    for url in plots.values():
        assert _markers(_svg_ok(client.get(url)), "episodes") == {"episodes": 3}
    page = client.get(f"/policies/{pid}")
    assert plots["p-study"].replace("&", "&amp;") in page.text and "p-legacy" in page.text
    alias = _svg_ok(client.get(f"/plots/policies/iql/{CONTINUOUS}/best/returns.svg?protocol=p-study"))
    assert _markers(alias, "episodes") == {"episodes": 3}  # the alias resolves to trial-1
    for e in client.get(f"/api/policies/{logs['pid']}").json()["evaluations"]:
        assert _markers(_svg_ok(client.get(e["returns_plot"])), "episodes") == {"episodes": e["n_episodes"]}


@pytest.mark.parametrize("url, status, words", [
    (f"/plots/policies/iql/{CONTINUOUS}/trial-1/returns.svg?protocol=p-nope", 422,
     ["invalid protocol 'p-nope'", "p-study", "p-legacy"]),
    (f"/plots/policies/iql/{CONTINUOUS}/trial-1/returns.svg", 422, ["invalid protocol", "p-study"]),
    (f"/plots/policies/bc/{DISCRETE}/trial-0/returns.svg?protocol=p-study", 404, ["no re-evaluation"]),
    (f"/plots/policies/iql/{CONTINUOUS}/trial-9/returns.svg?protocol=p-study", 404, ["no policy"]),
    (f"/plots/policies/iqll/{CONTINUOUS}/trial-1/returns.svg?protocol=p-study", 404, ["unknown algorithm"]),
    (f"/policies/iql/{CONTINUOUS}/trial-1/mcap?protocol=p-nope", 422, ["invalid protocol", "p-legacy"]),
    (f"/policies/iql/{CONTINUOUS}/trial-1/mcap?protocol=p-study", 404, ["not served: no log recorded"]),
])
def test_evaluation_urls_name_the_valid_protocols(client, url, status, words):  # noqa: F811
    r = client.get(url)
    assert r.status_code == status, r.text
    text = r.text.replace("&#39;", "'")
    for w in words:
        assert w in text, text


def test_mcap_logs_are_served_only_from_inside_the_zoo(client, logs, zoo):  # noqa: F811
    data = client.get(f"/api/policies/{logs['pid']}").json()
    mcap = {e["protocol_id"]: e["mcap"] for e in data["evaluations"]}
    served = {p for p, m in mcap.items() if m["served"]}
    assert served == {"p-inside", "p-inside-abs"}
    assert mcap["p-passwd"]["reason"] == "not an .mcap file"
    for p in ("p-outside-abs", "p-dotdot", "p-dotdot-deep", "p-symlink"):
        assert mcap[p]["reason"] == "outside the zoo's folder" and mcap[p]["url"] is None, p
    assert mcap["p-missing"]["reason"] == "no such file"
    want = logs["inside"].read_bytes()
    for p in served:
        r = client.get(mcap[p]["url"])
        assert r.status_code == 200 and r.content == want
        assert r.headers["x-content-sha256"] == hashlib.sha256(want).hexdigest()
        assert r.headers["content-type"] == "application/octet-stream"
        assert "attachment" in r.headers["content-disposition"]
    base = f"/policies/{logs['pid']}/mcap"
    for p in sorted(set(mcap) - served):
        r = client.get(base, params={"protocol": p})
        assert r.status_code == 404 and "not served" in r.text, (p, r.text)
        assert b"root:" not in r.content and logs["outside"].read_bytes() not in r.content
        assert str(zoo) not in r.text
    page = client.get(f"/policies/{logs['pid']}")
    assert page.status_code == 200
    assert page.text.count(f"{base}?protocol=") == 2  # the two served logs, nothing else linked
    # names only: zoo-relative inside the zoo, the file name alone outside it; no server folder
    assert mcap["p-inside"]["name"] == mcap["p-inside-abs"]["name"] == "audit/bc-study.mcap"
    assert mcap["p-missing"]["name"] == "audit/none.mcap" and mcap["p-missing"]["inside_zoo"]
    assert mcap["p-passwd"]["name"] == "passwd" and not mcap["p-passwd"]["inside_zoo"]
    for p in ("p-outside-abs", "p-dotdot", "p-dotdot-deep"):
        assert mcap[p]["name"] == "outside.mcap" and not mcap[p]["inside_zoo"], p
    assert mcap["p-symlink"]["name"] == "link.mcap" and not mcap["p-symlink"]["inside_zoo"]
    assert '<code>passwd</code> <span class="note">not served' in page.text
    api_text = client.get(f"/api/policies/{logs['pid']}").text
    for text in (page.text, api_text):
        assert str(zoo.parent) not in text and "/etc/passwd" not in text and "../outside" not in text
        assert "mcap_path" not in text


def test_evaluation_text_is_escaped(client, logs):  # noqa: F811
    page = client.get(f"/policies/{logs['pid']}")
    assert page.status_code == 200 and "<script" not in page.text.lower()
    assert "&lt;script&gt;" in page.text
    [e] = [e for e in client.get(f"/api/policies/{logs['pid']}").json()["evaluations"] if e["protocol_id"] == SCRIPT]
    assert "%3Cscript%3E" in e["returns_plot"]
    assert _markers(_svg_ok(client.get(e["returns_plot"])), "episodes") == {"episodes": e["n_episodes"]}
    r = client.get(e["returns_plot"] + "x")  # a protocol it lacks: a JSON error, never markup
    assert r.status_code == 422 and r.headers["content-type"] == "application/json"
    assert r.headers["x-content-type-options"] == "nosniff" and "p-inside" in r.json()["error"]["message"]
    r = client.get(f"/policies/{logs['pid']}/mcap", params={"protocol": SCRIPT + "x"})  # an HTML error page
    assert r.status_code == 422 and "text/html" in r.headers["content-type"]
    assert "<script" not in r.text.lower() and "&lt;script&gt;" in r.text


def test_new_routes_are_in_the_api_docs(client):  # noqa: F811
    spec = client.get("/openapi.json").json()
    assert {"/api/analyze/subset", "/api/analyze/recommend"} <= set(spec["paths"])
    docs = client.get("/docs").text
    assert "GET /api/analyze/subset" in docs and "reward_sparsity" in docs
