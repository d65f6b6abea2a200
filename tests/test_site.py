"""The site's pages and JSON over a small real zoo (FastAPI's TestClient)."""

import hashlib
import json
import re
from pathlib import Path

import pytest
from conftest import CONTINUOUS, DISCRETE, TINY

SCRIPT = "<script>alert('x')</script>"
REPS = 100  # bootstrap replicates: the analysis library's bootstrap is a Python loop; keep tests fast
SCORES = {("bc", CONTINUOUS): [0.2, 0.9, 0.5, 0.7], ("iql", CONTINUOUS): [0.4, 0.6, None],
          ("bc", DISCRETE): [0.1, 0.3]}


def _hostile_copy(run_dir: Path, dest: Path, trial: int = 99) -> Path:
    """The run with a hyperparameter whose text is a script (rewritten with matching hashes)."""
    from safetensors.torch import load_file

    from jumpstart_zoo.artifacts.files import write_run

    tensors = load_file(str(run_dir / "model.safetensors"))
    config = json.loads((run_dir / "config.json").read_text())
    provenance = json.loads((run_dir / "provenance.json").read_text())
    config["hyperparameters"]["note"] = SCRIPT
    provenance["trial"] = trial
    provenance["evaluation"] = {"normalized_score": 0.05, "return_mean": 1.0, "return_std": 0.0,
                                "protocol_id": "p-test", "returns": [1.0]}
    return write_run(dest, tensors, config, provenance)


MEDIA_PID = f"bc/{CONTINUOUS}/trial-1"  # the pendulum's strongest baseline in publish_site_zoo


def quick_protocol(folder: Path) -> Path:
    """A 2-episode protocol file (for previews and rollouts recorded in tests)."""
    from eval_harness.protocol import Protocol, save_protocol

    return save_protocol(Protocol(episodes=2, num_envs=2, name="quick"), folder / "quick.json")


def record_rollouts(zoo: Path, policy_id: str, protocol: Path, folder: str | None = None) -> object:
    """``jumpstart-eval run ID --video <zoo>/videos/<folder or ID>`` in process: the harness
    records episode 0 into the zoo (and an MCAP log under ``<zoo>/audit/``); the result."""
    from eval_harness.evaluate import evaluate
    from eval_harness.protocol import load_protocol

    return evaluate(policy_id, load_protocol(protocol), zoo=zoo, progress=False, video_episodes=1,
                    video_dir=zoo / "videos" / (folder or policy_id),
                    mcap_path=zoo / "audit" / (policy_id.replace("/", "__") + ".mcap"))


def publish_site_zoo(base: Path, media: bool = False) -> Path:
    """bc and iql trials on the pendulum, bc on CartPole, one hostile trial (10 policies, 9 scored,
    scores set by hand), published to ``base/zoo``; the datasets must be available.

    ``media``: :data:`MEDIA_PID` (the pendulum's strongest baseline) is published with a preview
    rendered by the harness (``publish --with-video``), and the harness records a rollout of it
    into the zoo's ``videos/`` (``run --video``).
    """
    import jumpstart_zoo as jz
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    runs = []
    for (algo, ds), scores in SCORES.items():
        run = train(algo, ds, n_steps=2, seed=0, d3rlpy_kwargs=dict(TINY))
        for trial, score in enumerate(scores):
            ev = None if score is None else {"normalized_score": score, "return_mean": 10 * score,
                                             "return_std": 1.0, "protocol_id": "p-test",
                                             "returns": [10 * score] * 2}
            runs.append(export_run(run, base / f"{algo}-{ds}-{trial}", trial=trial, search="random",
                                   evaluation=ev))
        if (algo, ds) == ("bc", CONTINUOUS):
            runs.append(_hostile_copy(runs[-1], base / "hostile"))
    if not media:
        jz.publish(runs, zoo=base / "zoo", verify=False)
        return base / "zoo"
    star = base / f"bc-{CONTINUOUS}-1"
    jz.publish([r for r in runs if r != star], zoo=base / "zoo", verify=False)
    protocol = quick_protocol(base)
    jz.publish(star, zoo=base / "zoo", verify=False, with_video=True, protocol=str(protocol))
    record_rollouts(base / "zoo", MEDIA_PID, protocol)
    return base / "zoo"


@pytest.fixture(scope="module")
def zoo(minari_dir, tmp_path_factory):
    """The zoo of :func:`publish_site_zoo`, and two re-evaluations of one iql trial."""
    z = publish_site_zoo(tmp_path_factory.mktemp("site"))
    from jumpstart_zoo.manifest.evaluations import record_evaluations

    for protocol, score in (("p-study", 0.55), ("p-legacy", 0.65)):
        record_evaluations(z, [{"policy_id": f"iql/{CONTINUOUS}/trial-1", "protocol_id": protocol,
                                "protocol": json.dumps({"name": protocol}), "normalized_score": score,
                                "return_mean": 5.0, "return_std": 1.0, "n_episodes": 3,
                                "returns": [4.0, 5.0, 6.0], "lengths": [60, 60, 60], "seeds": [0, 1, 2],
                                "env_id": "InvertedPendulum-v5"}])
    return z


@pytest.fixture(scope="module")
def client(zoo, tmp_path_factory):
    from fastapi.testclient import TestClient

    from jumpstart_site import create_app

    db = tmp_path_factory.mktemp("db") / "site.db"
    with TestClient(create_app(zoo, f"sqlite:///{db}", bootstrap_reps=REPS)) as c:
        yield c


def test_home_shows_counts_and_the_leaderboard_by_action_space(client):
    data = client.get("/api/home").json()
    assert data["counts"]["policies"] == 10 and data["counts"]["datasets"] == 2
    assert data["counts"]["evaluated_policies"] == 9
    groups = {(r["group"], r["algorithm"]) for r in data["leaderboard"]}
    assert groups == {("continuous", "bc"), ("continuous", "iql"), ("discrete", "bc")}
    [bc] = [r for r in data["leaderboard"] if r["group"] == "continuous" and r["algorithm"] == "bc"]
    # top 25% of bc's 5 pendulum trials (0.2, 0.9, 0.5, 0.7, 0.05): ceil(1.25) = 2 → mean(0.9, 0.7)
    assert bc["iqm"] == pytest.approx(0.8) and bc["iqm_low"] <= bc["iqm"] <= bc["iqm_high"]
    assert client.get("/api/home").json()["leaderboard"] == data["leaderboard"]  # seeded bootstrap
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "IQM" in page.text and data["plot"] in page.text.replace("&amp;", "&")
    svg = client.get(data["plot"])
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    assert svg.content.lstrip().startswith(b"<?xml") and b"<svg" in svg.content
    assert client.get("/api/home?group=collection").json()["leaderboard"][0]["group"] == "Demo"


def test_dataset_page_has_scores_best_p95_and_the_snippet(client):
    from jumpstart_zoo.train.baselines import p95_trial

    data = client.get(f"/api/datasets/{CONTINUOUS}").json()
    algos = {a["algorithm"]: a for a in data["algorithms"]}
    assert set(algos) == {"bc", "iql"}
    bc = algos["bc"]
    assert bc["dataset_score"] == pytest.approx(0.8) and bc["n_trials"] == 5
    assert bc["best"]["policy_id"] == f"bc/{CONTINUOUS}/trial-1"
    zoo_url = client.app.state.site.zoo_url
    assert bc["p95_trial"]["policy_id"] == p95_trial(zoo_url, "bc", CONTINUOUS)["policy_id"]
    registry = client.app.state.site.registry
    for a in data["algorithms"]:  # the page's alias rule is the registry's
        assert a["best"]["policy_id"] == registry.resolve(f"{a['algorithm']}/{CONTINUOUS}/best")["policy_id"]
        assert a["p95_baseline"] is None
    assert f'jz.load("{bc["p95_trial"]["policy_id"]}")' in bc["snippet"]["load"]
    assert bc["snippet"]["retrain"] == f"jumpstart-zoo retrain-p95 --algorithm bc --dataset {CONTINUOUS} --seeds 5"
    assert bc["best"]["hyperparameters"] == json.loads(
        client.app.state.site.registry.resolve(f"bc/{CONTINUOUS}/trial-1")["hyperparameters"])
    page = client.get(f"/datasets/{CONTINUOUS}")
    assert page.status_code == 200 and "retrain-p95" in page.text and "jz.load(&#34;" in page.text


def test_policy_page_and_verified_downloads(client, zoo):
    from conftest import artifact_folder

    pid = f"iql/{CONTINUOUS}/trial-1"
    data = client.get(f"/api/policies/{pid}").json()
    assert data["policy_id"] == pid and data["fields"]["normalized_score"] == 0.6
    assert data["config"]["algorithm"] == "iql" and data["provenance"]["dataset"]["name"]
    assert data["card"].startswith("---")
    assert {f["name"] for f in data["files"]} == {"model.safetensors", "config.json", "provenance.json",
                                                  "README.md"}
    assert all("path" not in f for f in data["files"])  # server paths never shown
    folder = artifact_folder(zoo, pid)
    for f in data["files"]:
        r = client.get(f["url"])
        assert r.status_code == 200, r.text
        assert hashlib.sha256(r.content).hexdigest() == f["sha256"] == r.headers["x-content-sha256"]
        assert r.content == (folder / f["name"]).read_bytes()
    page = client.get(f"/policies/{pid}")
    assert page.status_code == 200 and data["files"][0]["sha256"] in page.text
    assert {(e["protocol_id"], e["normalized_score"]) for e in data["evaluations"]} == \
        {("p-study", 0.55), ("p-legacy", 0.65)}
    assert [e["returns"] for e in data["evaluations"]] == [[4.0, 5.0, 6.0]] * 2
    assert "p-legacy" in page.text and "0: 4.0, 1: 5.0, 2: 6.0" in page.text
    assert client.get("/api/home").json()["counts"]["recorded_evaluations"] == 2
    best = client.get(f"/api/policies/iql/{CONTINUOUS}/best").json()
    assert best["policy_id"] == pid and best["requested"] == f"iql/{CONTINUOUS}/best"


def test_a_changed_file_is_refused_not_served(client, zoo):
    from conftest import artifact_folder

    pid = f"bc/{DISCRETE}/trial-0"
    card = artifact_folder(zoo, pid) / "README.md"
    original = card.read_bytes()
    try:
        card.write_bytes(original.replace(b"bc", b"xx", 1))
        r = client.get(f"/policies/{pid}/files/README.md")
        assert r.status_code == 500 and "IntegrityError" in r.text
        assert original.decode()[:200] not in r.text and str(zoo) not in r.text
    finally:
        card.write_bytes(original)


def test_script_text_is_escaped_on_every_page(client):
    pid = f"bc/{CONTINUOUS}/trial-99"
    data = client.get(f"/api/policies/{pid}").json()
    assert data["hyperparameters"]["note"] == SCRIPT and SCRIPT in data["card"]
    for url in (f"/policies/{pid}", f"/datasets/{CONTINUOUS}", "/search?sort=score&order=asc"):
        page = client.get(url)
        assert page.status_code == 200
        assert "<script" not in page.text.lower(), url
    assert "&lt;script&gt;" in client.get(f"/policies/{pid}").text
    # the hostile row is the lowest-scored bc trial: the dataset page shows it nowhere as markup,
    # and a search sorted ascending lists it first
    assert client.get("/api/search?sort=score&order=asc&per_page=1").json()["rows"][0]["policy_id"] == pid


@pytest.mark.parametrize("query", [
    {}, {"algorithm": "bc"}, {"algorithm": ["bc", "iql"], "sort": "id", "order": "asc"},
    {"dataset": CONTINUOUS, "min_score": "0.3", "max_score": "0.7"}, {"collection": "Demo", "sort": "trial"},
    {"status": "any", "sort": "return", "order": "asc"}, {"expert_source": "scripted"},
])
def test_search_agrees_with_the_librarys_filter(client, zoo, query):
    import jumpstart_zoo as jz

    got = client.get("/api/search", params={**query, "per_page": 200}).json()
    single = {k: v for k, v in query.items() if k in ("algorithm", "dataset", "collection", "expert_source")}
    bounds = {k: float(query[k]) for k in ("min_score", "max_score") if k in query}
    want = jz.list_policies(zoo=zoo, **single, **bounds,
                            sort=query.get("sort", "score"), ascending=query.get("order") == "asc")
    if query.get("status") == "any":
        assert got["total"] == 10  # no failed rows in this zoo
    assert [r["policy_id"] for r in got["rows"]] == list(want["policy_id"])
    assert got["total"] == len(want)


def test_the_search_form_as_a_browser_submits_it(client):
    form = {"algorithm": "", "dataset": "", "collection": "Demo", "expert_source": "", "status": "published",
            "min_score": "", "max_score": "0.5", "sort": "score", "order": "desc"}
    r = client.get("/search", params=form)
    assert r.status_code == 200, r.text
    got = client.get("/api/search", params=form).json()
    assert got["total"] == 6 and f"{got['total']} policies" in r.text  # 0.2 0.5 0.05 0.4 0.1 0.3
    assert all(row["normalized_score"] <= 0.5 for row in got["rows"])


def test_search_paginates(client):
    first = client.get("/api/search?per_page=3").json()
    second = client.get("/api/search?per_page=3&page=2").json()
    assert first["total"] == 10 and first["pages"] == 4 and len(first["rows"]) == 3
    assert not {r["policy_id"] for r in first["rows"]} & {r["policy_id"] for r in second["rows"]}
    page = client.get("/search?per_page=3&page=2&algorithm=bc")
    assert page.status_code == 200 and "page=3" in page.text and "page=1" in page.text


@pytest.mark.parametrize("url, status, words", [
    ("/api/search?algorithm=iqll", 422, ["algorithm", "did you mean 'iql'", "valid: bc, bcp"]),
    ("/api/search?dataset=nope", 422, ["invalid dataset 'nope'", "valid:"]),
    ("/api/search?collection=mujoco", 422, ["did you mean 'MuJoCo'"]),
    ("/api/search?status=deleted", 422, ["published, failed, any"]),
    ("/api/search?sort=../../etc/passwd", 422, ["invalid sort", "score, return"]),
    ("/api/search?order=sideways", 422, ["desc, asc"]),
    ("/api/search?min_score=nan", 422, ["finite"]),
    ("/api/search?min_score=1e999", 422, ["finite"]),
    ("/api/search?max_score=abc", 422, ["expected a number"]),
    ("/api/search?min_score=0.9&max_score=0.1", 422, ["greater than max_score"]),
    ("/api/search?page=0", 422, ["invalid page"]),
    ("/api/search?per_page=100000", 422, ["invalid per_page"]),
    ("/api/search?page=x", 422, ["invalid page"]),
    ("/api/home?group=../x", 422, ["action_space, collection, expert_source"]),
    ("/api/datasets/antmaze-larg-play", 404, ["did you mean 'antmaze-large-play'"]),
    ("/api/datasets/..%2F..%2Fetc", 404, ["no such page"]),  # %2F is a separator: no route
    ("/api/policies/iqll/demo-invertedpendulum-expert/trial-0", 404, ["unknown algorithm 'iqll'"]),
    ("/api/policies/iql/demo-invertedpendulum-expert/trial-x", 404, ["unknown selector"]),
    ("/api/policies/iql/demo-invertedpendulum-expert/trial-7", 404, ["no policy"]),
    ("/api/policies/IQL/demo-invertedpendulum-expert/trial-0", 404, ["lower-case"]),
    ("/api/policies/iql/demo-invertedpendulum-expert/best@main", 404, ["one revision"]),
    ("/policies/iql/demo-invertedpendulum-expert/trial-0/files/..%2F..%2Fmanifests%2Fpolicies.parquet", 404,
     ["no such page"]),
    ("/policies/iql/demo-invertedpendulum-expert/trial-0/files/%2E%2E", 404, ["no artifact file '..'"]),
    ("/policies/iql/demo-invertedpendulum-expert/trial-0/files/.zoo.lock", 404,
     ["no artifact file", "model.safetensors, config.json"]),
    ("/policies/iql/demo-invertedpendulum-expert/trial-0/files/data.bin", 404, ["no artifact file"]),
    ("/policies/iql/demo-invertedpendulum-expert/../../../manifests", 404, []),
    ("/nowhere", 404, ["no such page"]),
    ("/api/policies/iql/demo-invertedpendulum-expert/" + "x" * 5000, 404, ["selector is longer than 100"]),
    ("/api/search?max_score=" + "9" * 5000, 422, ["invalid max_score", "finite"]),
    ("/api/policies/iql/demo-invertedpendulum-expert/p95", 404, ["no policy", "in zoo this zoo", "alias 'p95'"]),
])
def test_hostile_urls_get_one_clear_message(client, url, status, words):
    r = client.get(url)
    assert r.status_code == status, (url, r.text)
    if url.startswith("/api/"):
        message = r.json()["error"]["message"]
        assert "\n" not in message and str(client.app.state.site.zoo_url) not in message
    else:
        message = r.text
    for w in words:
        assert w in message.replace("&#39;", "'"), (url, message)


def test_hostile_pages_render_html_errors_and_escape_the_value(client):
    r = client.get("/search", params={"algorithm": SCRIPT})
    assert r.status_code == 422 and "text/html" in r.headers["content-type"]
    assert "<script" not in r.text and "&lt;script&gt;" in r.text
    r = client.get("/datasets/%3Cscript%3Ex")
    assert r.status_code == 404 and "<script" not in r.text and "&lt;script&gt;x" in r.text


def test_openapi_and_docs_need_no_network(client):
    spec = client.get("/openapi.json").json()
    assert {"/api/home", "/api/search", "/api/datasets/{dataset}", "/api/analyze",
            "/api/policies/{algorithm}/{dataset}/{selector}"} <= set(spec["paths"])
    docs = client.get("/docs")
    assert docs.status_code == 200 and "GET /api/search" in docs.text and "per_page" in docs.text
    for url in ("/", "/docs", "/search", f"/datasets/{CONTINUOUS}", f"/policies/bc/{CONTINUOUS}/trial-0"):
        page = client.get(url)
        assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:)?//", page.text), url  # nothing from elsewhere
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert page.headers["x-content-type-options"] == "nosniff"
    css = client.get("/static/site.css")
    assert css.status_code == 200 and "http" not in css.text  # vendored, nothing fetched


def test_the_index_and_leaderboard_follow_a_new_publish(zoo, tmp_path):
    import shutil

    from conftest import artifact_folder
    from fastapi.testclient import TestClient

    import jumpstart_zoo as jz
    from jumpstart_site import create_app

    copy = tmp_path / "zoo"
    shutil.copytree(zoo, copy)
    run = tmp_path / "run"
    run.mkdir()
    for name in ("model.safetensors", "config.json", "provenance.json"):
        shutil.copy(artifact_folder(copy, f"bc/{DISCRETE}/trial-0") / name, run / name)
    with TestClient(create_app(copy, f"sqlite:///{tmp_path / 'db.sqlite'}", bootstrap_reps=REPS)) as c:
        site = c.app.state.site
        assert c.get("/api/search").json()["total"] == 10
        index = site.index()
        assert site.index() is index  # unchanged manifest: the same index
        jz.publish(_hostile_copy(run, tmp_path / "new", trial=7), zoo=copy, verify=False)
        assert c.get("/api/search").json()["total"] == 11 and site.index() is not index
        assert c.get("/api/home").json()["counts"]["policies"] == 11
        assert c.get(f"/api/search?dataset={DISCRETE}&sort=trial").json()["rows"][0]["policy_id"] == \
            f"bc/{DISCRETE}/trial-7"
        from jumpstart_zoo.manifest.evaluations import record_evaluations

        pid = f"bc/{DISCRETE}/trial-7"
        assert c.get(f"/api/policies/{pid}").json()["evaluations"] == []
        record_evaluations(copy, [{"policy_id": pid, "protocol_id": "p-new", "protocol": "{}",
                                   "normalized_score": 0.5, "return_mean": 1.0, "return_std": 0.0,
                                   "n_episodes": 1, "returns": [1.0], "lengths": [5], "seeds": [0]}])
        assert [e["protocol_id"] for e in c.get(f"/api/policies/{pid}").json()["evaluations"]] == ["p-new"]
        assert c.get("/api/home").json()["counts"]["recorded_evaluations"] == 3


def test_analyze_shows_the_papers_table_beside_the_zoo(client):
    data = client.get("/api/analyze").json()
    assert data["paper_rows"] > 100 and data["zoo_rows"] == 3 and data["both"] == []
    assert {r["group"] for r in data["paper_leaderboard"]} >= {"AntMaze", "MuJoCo"}
    assert {r["group"] for r in data["zoo_leaderboard"]} == {"Demo"}
    page = client.get("/analyze?group=expert_source")
    assert page.status_code == 200 and "Published (paper" in page.text
    assert client.get("/api/analyze?group=nope").status_code == 422


def test_analyze_lists_the_differences_where_both_have_a_score():
    from types import SimpleNamespace

    import pandas as pd

    from jumpstart_site.analyze import analyze, paper_scores

    paper = paper_scores()
    row = paper[(paper["dataset"] == "hopper-expert") & (paper["algorithm"] == "iql")].iloc[0]
    zoo = pd.DataFrame([{"dataset": "hopper-expert", "algorithm": "iql", "score": row["score"] + 0.1,
                         "n_trials": 4, "collection": "MuJoCo"}])
    board = pd.DataFrame(columns=["group"])
    site = SimpleNamespace(bootstrap_reps=REPS,
                           summary=lambda: SimpleNamespace(scores=zoo, board=lambda g: board))
    [both] = analyze(site, "collection")["both"]
    assert both["dataset"] == "hopper-expert" and both["difference"] == pytest.approx(0.1)
    assert both["zoo_trials"] == 4


def test_alias_rule_prefers_the_tagged_row():
    from jumpstart_site.views import alias_row

    rows = [{"policy_id": "bc/x/trial-0", "aliases": [], "normalized_score": 0.9},
            {"policy_id": "bc/x/seed-0", "aliases": ["p95", "best"], "normalized_score": 0.5},
            {"policy_id": "bc/x/trial-1", "aliases": None, "normalized_score": None}]
    assert alias_row(rows, "best")["policy_id"] == "bc/x/seed-0"
    assert alias_row(rows, "p95")["policy_id"] == "bc/x/seed-0"
    untagged = [rows[0], rows[2], {**rows[0], "policy_id": "bc/x/trial-2"}]
    assert alias_row(untagged, "best")["policy_id"] == "bc/x/trial-0"  # ties: smallest id
    assert alias_row(untagged, "p95") is None
