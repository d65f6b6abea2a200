"""Submissions: upload validation (the attacks as tests), tokens, CSRF, the queue and real workers."""

from __future__ import annotations

import json
import pickle
import struct
import threading
from pathlib import Path

import pytest
from conftest import CONTINUOUS, reweighted_run, site_world

SCRIPT = "<script>alert('x')</script>"
REPS = 50


def _parts(run_dir: Path, **extra: bytes) -> dict:
    files = {name: (name, (run_dir / name).read_bytes(), "application/octet-stream")
             for name in ("model.safetensors", "config.json", "provenance.json")}
    for name, data in extra.items():
        files[name.replace("_", ".")] = (name.replace("_", "."), data, "application/octet-stream")
    return files


def _auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def env(minari_dir, tmp_path_factory):
    """A zoo with one bc trial, a run to submit, a site over both (protocol ``demo``, 10 episodes)."""
    return site_world(tmp_path_factory.mktemp("submit"))


@pytest.fixture(scope="module")
def app_and_tokens(env, tmp_path_factory):
    from fastapi.testclient import TestClient

    from jumpstart_site import create_app
    from jumpstart_site.auth import create_token

    db = tmp_path_factory.mktemp("db") / "site.db"
    data = tmp_path_factory.mktemp("data")
    app = create_app(env["zoo"], f"sqlite:///{db}", bootstrap_reps=REPS, data_dir=data, protocol="demo",
                     model_max_bytes=2 * 2**20)
    engine = app.state.site.engine
    tokens = {"user": create_token(engine, "alice", rate_per_hour=1000),
              "maintainer": create_token(engine, "maria", maintainer=True, rate_per_hour=1000),
              "slow": create_token(engine, "sam", rate_per_hour=2)}
    with TestClient(app) as client:
        yield client, tokens, data, f"sqlite:///{db}"


@pytest.fixture
def client(app_and_tokens):
    return app_and_tokens[0]


@pytest.fixture
def tokens(app_and_tokens):
    return app_and_tokens[1]


def _stored_blobs(data: Path) -> set[str]:
    return {p.name for p in (data / "blobs").rglob("*") if p.is_file()}


def _leftovers(data: Path) -> list[Path]:
    return [p for p in (data / "tmp").glob("*") if p.is_file()] if (data / "tmp").exists() else []


def _count_submissions(client) -> int:
    return client.get("/api/submissions?per_page=1").json()["total"]


def _refused(client, app_and_tokens, files, status, needle, token="user"):
    """Post ``files``; assert the status and message, and that nothing was stored or left."""
    data = app_and_tokens[2]
    before_blobs, before_n = _stored_blobs(data), _count_submissions(client)
    r = client.post("/api/submissions", files=files, headers=_auth(app_and_tokens[1][token]))
    assert r.status_code == status, r.text
    assert needle in r.json()["error"]["message"], r.json()
    assert _stored_blobs(data) == before_blobs and _count_submissions(client) == before_n
    assert _leftovers(data) == []
    return r.json()["error"]


# ----------------------------------------------------------------- accepting
def test_a_valid_submission_is_stored_content_addressed_and_queued(client, tokens, env, app_and_tokens):
    data = app_and_tokens[2]
    claimed = json.dumps({"normalized_score": 0.99, "note": "trust me"}).encode()
    r = client.post("/api/submissions", files=_parts(env["run"], claimed_json=claimed),
                    data={"title": "my bc"}, headers=_auth(tokens["user"]))
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["duplicate"] is False and body["algorithm"] == "bc" and body["dataset"] == CONTINUOUS
    sub = client.get(f"/api/submissions/{body['submission_id']}").json()
    assert sub["state"] == "PENDING" and sub["tier"] == "claimed" and sub["claimed"]["normalized_score"] == 0.99
    import hashlib

    for name in ("model.safetensors", "config.json", "provenance.json"):
        sha = hashlib.sha256((env["run"] / name).read_bytes()).hexdigest()
        assert sub["files"][name]["sha256"] == sha
        assert (data / "blobs" / "sha256" / sha[:2] / sha[2:4] / sha).read_bytes() == (env["run"] / name).read_bytes()
    again = client.post("/api/submissions", files=_parts(env["run"]), headers=_auth(tokens["user"]))
    assert again.status_code == 200 and again.json()["duplicate"] is True
    assert again.json()["submission_id"] == body["submission_id"]
    assert _leftovers(data) == []


# ----------------------------------------------------------------- attacks
def test_a_pickle_renamed_model_safetensors_is_refused(client, env, app_and_tokens):
    files = _parts(env["run"])
    files["model.safetensors"] = ("model.safetensors", pickle.dumps({"w": [1.0] * 10}), "application/octet-stream")
    _refused(client, app_and_tokens, files, 422, "not a safetensors file")


def test_an_oversized_upload_is_refused_while_streaming(client, env, app_and_tokens):
    files = _parts(env["run"])
    files["model.safetensors"] = ("model.safetensors", b"\0" * (3 * 2**20), "application/octet-stream")
    err = _refused(client, app_and_tokens, files, 413, "larger than its limit")
    assert err["type"] == "UploadTooLarge"


def _header_file(header: dict, data_len: int) -> bytes:
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + b"\0" * data_len


def test_a_header_claiming_a_million_tensors_is_refused(client, env, app_and_tokens):
    header = {f"t{i}": {"dtype": "F32", "shape": [0], "data_offsets": [0, 0]} for i in range(1_000_000)}
    files = _parts(env["run"])
    files["model.safetensors"] = ("model.safetensors", _header_file(header, 0), "application/octet-stream")
    r = client.post("/api/submissions", files=files, headers=_auth(app_and_tokens[1]["user"]))
    assert r.status_code in (413, 422), r.text
    # within the size cap: 20,000 tensors
    header = {f"t{i}": {"dtype": "F32", "shape": [0], "data_offsets": [0, 0]} for i in range(20_000)}
    files["model.safetensors"] = ("model.safetensors", _header_file(header, 0), "application/octet-stream")
    _refused(client, app_and_tokens, files, 422, "20000 tensors (at most 10000)")


def test_overlapping_offsets_and_bad_dtypes_are_refused(client, env, app_and_tokens):
    files = _parts(env["run"])
    overlap = {"a": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]},
               "b": {"dtype": "F32", "shape": [4], "data_offsets": [8, 24]}}
    files["model.safetensors"] = ("model.safetensors", _header_file(overlap, 24), "application/octet-stream")
    _refused(client, app_and_tokens, files, 422, "overlaps the previous one")
    past = {"a": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}
    files["model.safetensors"] = ("model.safetensors", _header_file(past, 8), "application/octet-stream")
    _refused(client, app_and_tokens, files, 422, "the data buffer has 8")
    obj = {"a": {"dtype": "O", "shape": [1], "data_offsets": [0, 8]}}
    files["model.safetensors"] = ("model.safetensors", _header_file(obj, 8), "application/octet-stream")
    _refused(client, app_and_tokens, files, 422, "valid: F64, F32")


def test_path_tricks_in_part_names_and_filenames_are_refused(client, env, app_and_tokens):
    files = _parts(env["run"])
    files["../model.safetensors"] = files.pop("model.safetensors")
    _refused(client, app_and_tokens, files, 422, "is not a part of a submission")
    files = _parts(env["run"])
    files["config.json"] = ("../../etc/passwd", files["config.json"][1], "application/json")
    _refused(client, app_and_tokens, files, 422, "holds a path")
    files = _parts(env["run"])
    files.pop("provenance.json")
    _refused(client, app_and_tokens, files, 422, "'provenance.json': is missing")


def test_a_config_that_does_not_match_the_weights_or_schema_is_refused(client, env, app_and_tokens, tmp_path):
    cfg = json.loads((env["run"] / "config.json").read_text())
    cfg["hyperparameters"]["learning_rate"] = 0.5  # the header binds the original config's sha256
    files = _parts(env["run"])
    files["config.json"] = ("config.json", json.dumps(cfg).encode(), "application/json")
    _refused(client, app_and_tokens, files, 422, "config_sha256")
    cfg["algorithm"] = "ppo"
    files["config.json"] = ("config.json", json.dumps(cfg).encode(), "application/json")
    _refused(client, app_and_tokens, files, 422, "unknown algorithm")
    prov = json.loads((env["run"] / "provenance.json").read_text())
    prov["dataset"]["name"] = "no-such-dataset"
    files = _parts(env["run"])
    files["provenance.json"] = ("provenance.json", json.dumps(prov).encode(), "application/json")
    _refused(client, app_and_tokens, files, 422, "no-such-dataset")
    files = _parts(env["run"], claimed_json=json.dumps({"normalized_score": "high"}).encode())
    _refused(client, app_and_tokens, files, 422, "normalized_score must be a finite number")


def test_no_token_wrong_token_and_revoked_token_are_refused(client, env, app_and_tokens):
    from jumpstart_site.auth import create_token, revoke_token

    site = client.app.state.site
    for headers, needle in (({}, "an API token is required"),
                            (_auth("jz_" + "a" * 43), "unknown or revoked"),
                            (_auth("letmein"), "not a token of this site"),
                            ({"Authorization": "Basic abc"}, "Bearer")):
        r = client.post("/api/submissions", files=_parts(env["run"]), headers=headers)
        assert r.status_code == 401 and needle in r.json()["error"]["message"], r.text
    t = create_token(site.engine, "eve")
    assert revoke_token(site.engine, t)
    r = client.post("/api/submissions", files=_parts(env["run"]), headers=_auth(t))
    assert r.status_code == 401
    assert _leftovers(app_and_tokens[2]) == []


def test_the_rate_limit_is_per_token(client, env, tokens, tmp_path):
    codes = []
    for i in range(3):
        run = reweighted_run(env["run"], tmp_path / f"r{i}", 1.0 + (i + 1) / 100)
        codes.append(client.post("/api/submissions", files=_parts(run), headers=_auth(tokens["slow"])).status_code)
    assert codes == [201, 201, 429]
    run = reweighted_run(env["run"], tmp_path / "other", 1.5)
    assert client.post("/api/submissions", files=_parts(run), headers=_auth(tokens["user"])).status_code == 201


def test_html_in_every_text_field_is_escaped_on_every_page(client, env, tokens, tmp_path):
    run = reweighted_run(env["run"], tmp_path / "html", 0.77)
    claimed = json.dumps({"normalized_score": 0.1, "note": SCRIPT, "protocol": SCRIPT}).encode()
    r = client.post("/api/submissions", files=_parts(run, claimed_json=claimed), data={"title": SCRIPT},
                    headers=_auth(tokens["user"]))
    assert r.status_code == 201, r.text
    sid = r.json()["submission_id"]
    bad = client.post("/api/submissions", files=_parts(run), data={"title": "\x00" + SCRIPT},
                      headers=_auth(tokens["user"]))
    assert bad.status_code == 422 and "printable" in bad.json()["error"]["message"]
    for page in (f"/submissions/{sid}", "/submissions", "/results", "/submit"):
        text = client.get(page).text
        assert SCRIPT not in text, page
    assert "&lt;script&gt;" in client.get(f"/submissions/{sid}").text


def test_twenty_concurrent_submissions_none_lost_none_duplicated(app_and_tokens, env, tmp_path):
    """Through a real server: 20 distinct policies and 5 repeats of one, posted at once."""
    import httpx
    import uvicorn

    client, tokens = app_and_tokens[0], app_and_tokens[1]
    runs = [reweighted_run(env["run"], tmp_path / f"c{i}", 2.0 + i / 10) for i in range(20)]
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(client.app, host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        import time

        while not server.started:
            time.sleep(0.05)
        results: list = [None] * 25

        def post(i: int) -> None:
            run = runs[i] if i < 20 else runs[0]
            with httpx.Client(timeout=120) as h:
                results[i] = h.post(f"http://127.0.0.1:{port}/api/submissions", files=_parts(run),
                                    headers=_auth(tokens["user"]))

        threads = [threading.Thread(target=post, args=(i,)) for i in range(25)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        server.should_exit = True
        thread.join(timeout=30)
    codes = [r.status_code for r in results]
    assert all(c in (200, 201) for c in codes), [r.text for r in results if r.status_code not in (200, 201)]
    ids = [r.json()["submission_id"] for r in results]
    assert len(set(ids[:20])) == 20 and set(ids[20:]) == {ids[0]}
    assert sum(not r.json()["duplicate"] for r in results) == 20
    listed = {s["id"] for s in client.get("/api/submissions?per_page=200").json()["submissions"]}
    assert set(ids) <= listed


# ----------------------------------------------------------------- the form
def test_the_form_needs_its_csrf_pair_and_redirects_to_the_submission(client, env, tokens, tmp_path):
    page = client.get("/submit")
    assert page.status_code == 200 and "csrf" in page.text
    csrf = page.cookies.get("jz_csrf")
    assert csrf and f'value="{csrf}"' in page.text
    run = reweighted_run(env["run"], tmp_path / "form", 3.3)
    no_field = client.post("/submit", files=_parts(run), data={"token": tokens["user"]})
    assert no_field.status_code == 403 and "CSRF" in no_field.text
    wrong = client.post("/submit", files=_parts(run), data={"token": tokens["user"], "csrf": "x" * 43})
    assert wrong.status_code == 403
    other_origin = client.post("/submit", files=_parts(run), data={"token": tokens["user"], "csrf": csrf},
                               headers={"Origin": "https://evil.example"})
    assert other_origin.status_code == 403 and "another origin" in other_origin.text
    ok = client.post("/submit", files=_parts(run), data={"token": tokens["user"], "csrf": csrf},
                     follow_redirects=False)
    assert ok.status_code == 303 and ok.headers["location"].startswith("/submissions/")
    assert "PENDING" in client.get(ok.headers["location"]).text


# ----------------------------------------------------------------- maintainers and claims
def test_maintainer_routes_refuse_other_tokens(client, tokens):
    r = client.post("/api/submissions/1/rerun", headers=_auth(tokens["user"]))
    assert r.status_code == 403
    r = client.post("/api/results/1/flag", json={"reason": "x"}, headers=_auth(tokens["user"]))
    assert r.status_code == 403
    r = client.post("/api/submissions/999999/rerun", headers=_auth(tokens["maintainer"]))
    assert r.status_code == 404


def test_a_claimed_scores_table_is_stored_as_claimed_only(client, tokens):
    csv = (f"collection,dataset,algorithm,score\nDemo,{CONTINUOUS},newalgo,0.93\n"
           f"Demo,{CONTINUOUS},otheralgo,0.91\n").encode()
    r = client.post("/api/claimed-scores", files={"scores.csv": ("scores.csv", csv, "text/csv")},
                    headers=_auth(tokens["user"]))
    assert r.status_code == 201, r.text
    body = r.json()
    assert {k: body[k] for k in ("stored", "duplicates", "tier")} == {"stored": 2, "duplicates": 0,
                                                                      "tier": "claimed"}
    again = client.post("/api/claimed-scores", files={"scores.csv": ("scores.csv", csv, "text/csv")},
                        headers=_auth(tokens["user"]))  # the same table: stored once, its ids returned
    assert again.status_code == 200 and again.json()["stored"] == 0 and again.json()["ids"] == body["ids"]
    rows = client.get("/api/results?tier=claimed").json()["results"]
    assert {r["algorithm"] for r in rows} == {"newalgo", "otheralgo"} and all(r["tier"] == "claimed" for r in rows)
    assert client.get("/api/results?tier=verified").json()["results"] == [] or all(
        r["algorithm"] not in ("newalgo", "otheralgo") for r in client.get("/api/results?tier=verified").json()["results"])
    for bad, needle in ((b"dataset,algo\nx,y\n", "columns must be"),
                        (b"dataset,algorithm,score\nnope,a,1\n", "unknown dataset"),
                        (f"dataset,algorithm,score\n{CONTINUOUS},a,nan\n".encode(), "finite number"),
                        (f"dataset,algorithm,score\n{CONTINUOUS},<b>,1\n".encode(), "algorithm must be"),
                        (f"dataset,algorithm,score\n{CONTINUOUS},a,1\n{CONTINUOUS},a,2\n".encode(), "twice"),
                        (f"dataset,algorithm,score,extra\n{CONTINUOUS},a,1,x\n".encode(), "columns must be")):
        r = client.post("/api/claimed-scores", files={"scores.csv": ("scores.csv", bad, "text/csv")},
                        headers=_auth(tokens["user"]))
        assert r.status_code == 422 and needle in r.json()["error"]["message"], r.text


def test_tiers_follow_where_a_score_comes_from():
    from jumpstart_site.contrib_views import tier_of
    from jumpstart_zoo.importer.release import RELEASE_PROTOCOL_ID

    assert tier_of(RELEASE_PROTOCOL_ID, verified=False) == "imported"
    assert tier_of("p-test", verified=False) == "claimed"
    assert tier_of(RELEASE_PROTOCOL_ID, verified=True) == "verified"
    assert tier_of(None, verified=False) == "claimed"


def test_a_maintainer_flags_a_result_and_it_stays_listed_with_the_reason(client, tokens):
    rows = client.get("/api/results?tier=claimed").json()["results"]
    if not rows:  # run alone: make one
        csv = f"dataset,algorithm,score\n{CONTINUOUS},flagme,0.5\n".encode()
        client.post("/api/claimed-scores", files={"scores.csv": ("scores.csv", csv, "text/csv")},
                    headers=_auth(tokens["user"]))
        rows = client.get("/api/results?tier=claimed").json()["results"]
    rid = rows[0]["id"]
    r = client.post(f"/api/results/{rid}/flag", json={"reason": "scores unverifiable " + SCRIPT},
                    headers=_auth(tokens["maintainer"]))
    assert r.status_code == 200, r.text
    listed = {x["id"]: x for x in client.get("/api/results").json()["results"]}
    assert listed[rid]["flags"][0]["reason"].startswith("scores unverifiable")
    page = client.get("/results").text
    assert "flagged: scores unverifiable &lt;script&gt;" in page and SCRIPT not in page
    assert client.post(f"/api/results/{rid}/flag", json={"reason": ""},
                       headers=_auth(tokens["maintainer"])).status_code == 422


def test_a_maintainer_rerun_queues_a_new_job(client, tokens, env):
    sid = client.post("/api/submissions", files=_parts(env["run"]), headers=_auth(tokens["user"])).json()["submission_id"]
    before = client.get(f"/api/submissions/{sid}").json()["jobs"]
    r = client.post(f"/api/submissions/{sid}/rerun", headers=_auth(tokens["maintainer"]))
    assert r.status_code == 201, r.text
    jobs = client.get(f"/api/submissions/{sid}").json()["jobs"]
    assert len(jobs) == len(before) + 1 and jobs[-1]["state"] == "PENDING"
    assert "re-run requested" in jobs[-1]["reason"]


def test_stored_blobs_are_checked_on_read_and_named_only_by_their_digest(tmp_path):
    from jumpstart_site.errors import NotFound
    from jumpstart_site.submissions.blobs import BlobStore
    from jumpstart_zoo.errors import IntegrityError

    blobs = BlobStore(tmp_path)
    sha = blobs.put_bytes(b"weights")
    assert blobs.read(sha, 100) == b"weights"
    blobs.path(sha).write_bytes(b"tampered")  # changed on disk after it was stored
    with pytest.raises(IntegrityError, match="changed on disk"):
        blobs.read(sha, 100)
    with pytest.raises(IntegrityError, match="over the 3 allowed"):
        blobs.read(sha, 3)
    for bad in ("../../etc/passwd", "A" * 64, sha[:-1]):
        with pytest.raises(NotFound, match="64 lower-case hex"):
            blobs.path(bad)


def test_a_crafted_evaluation_result_is_refused_by_the_worker(tmp_path):
    from jumpstart_site.errors import JobError
    from jumpstart_site.worker.loop import _read_result

    good = {"row": {"normalized_score": 0.5, "return_mean": 1.0, "return_std": 0.0, "n_episodes": 2,
                    "returns": [1.0, 1.0]}, "evaluation": {}}
    path = tmp_path / "result.json"
    path.write_text(json.dumps(good))
    assert _read_result(path)["row"]["n_episodes"] == 2
    for edit, needle in (({"normalized_score": float("nan")}, "normalized_score"),
                         ({"returns": [1.0]}, "n_episodes"), ({"returns": [1.0, None]}, "n_episodes"),
                         ({"return_mean": "high"}, "return_mean")):
        path.write_text(json.dumps({**good, "row": {**good["row"], **edit}}))
        with pytest.raises(JobError, match=needle):
            _read_result(path)
    path.write_text(json.dumps({"row": "x"}))
    with pytest.raises(JobError, match="lacks"):
        _read_result(path)
    path.write_bytes(b" " * (8 * 2**20 + 1))
    with pytest.raises(JobError, match="over"):
        _read_result(path)
