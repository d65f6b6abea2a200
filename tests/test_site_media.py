"""Policy pages over a zoo the harness really measured: tiers, score intervals, rollout videos.

The zoo: one bc trial trained and evaluated by the harness as ``train`` does (its provenance holds
the harness's evaluation), published with a preview the harness rendered (``--with-video``), and
re-run by the harness with ``--video`` into the zoo's ``videos/`` and an MCAP log (recorded in
its evaluations). Every check runs through FastAPI's client; ``test_site_browser`` plays the
videos in Chromium.
"""

import contextlib
import hashlib
import json
import os
import shutil

import numpy as np
import pytest
from conftest import CONTINUOUS, artifact_folder
from test_site import REPS, quick_protocol, record_rollouts

PID = f"bc/{CONTINUOUS}/trial-0"
URL = f"/policies/{PID}"


@pytest.fixture(scope="module")
def media(minari_dir, tmp_path_factory):
    import jumpstart_zoo as jz
    from eval_harness.batch import record_result
    from jumpstart_zoo.train.pipeline import train_and_export

    base = tmp_path_factory.mktemp("media")
    protocol = quick_protocol(base)
    run, _ = train_and_export("bc", CONTINUOUS, base / "run", steps=2, trial=0, search="random",
                              protocol=str(protocol), d3rlpy_kwargs={"batch_size": 8}, show_progress=False)
    zoo = base / "zoo"
    jz.publish(run, zoo=zoo, verify=False, with_video=True, protocol=str(protocol))
    result = record_rollouts(zoo, PID, protocol)
    record_result(result, zoo)
    return {"zoo": zoo, "protocol": protocol, "result": result, "base": base}


@pytest.fixture(scope="module")
def client(media, tmp_path_factory):
    from fastapi.testclient import TestClient

    from jumpstart_site import create_app

    db = tmp_path_factory.mktemp("db") / "site.db"
    with TestClient(create_app(media["zoo"], f"sqlite:///{db}", bootstrap_reps=REPS)) as c:
        yield c


@contextlib.contextmanager
def changed(path, edit):
    """``edit(path)`` for the block; the file's bytes restored afterwards."""
    original = path.read_bytes()
    try:
        edit(path)
        yield
    finally:
        path.unlink(missing_ok=True)
        path.write_bytes(original)


def _flip(path, at=200):
    data = bytearray(path.read_bytes())
    data[at] ^= 1
    path.write_bytes(bytes(data))


# ---------------------------------------------------------------- tiers and the score's interval
def test_a_trial_the_harness_measured_at_publish_says_so_with_its_protocol_and_log(client, media):
    import jumpstart_zoo as jz
    from eval_harness.protocol import load_protocol

    proto = load_protocol(media["protocol"])
    data = client.get(f"/api{URL}").json()
    tier = data["tier_detail"]
    assert data["tier"] == "measured-at-publish" and tier["label"] == "measured by the harness at publish"
    assert (tier["protocol_id"], tier["protocol_name"]) == (proto.id, "quick")
    # the zoo's re-run under the same seeded protocol gave the same returns: its log backs the tier
    ev = jz.info(PID, zoo=media["zoo"]).provenance["evaluation"]
    assert media["result"].returns == ev["returns"]
    assert tier["log"]["served"] and tier["log"]["name"] == f"audit/{PID.replace('/', '__')}.mcap"
    assert client.get(tier["log"]["url"]).content[:8] == b"\x89MCAP0\r\n"
    page = client.get(URL).text
    assert 'id="tier" class="tier">measured-at-publish<' in page
    assert "measured by the harness at publish" in page and "verified by this site" not in page
    assert f'<span class="protocol">quick</span> <code>{proto.id}</code>' in page
    assert str(media["zoo"]) not in page and str(media["zoo"]) not in json.dumps(data)


def test_the_score_interval_is_a_seeded_bootstrap_over_the_episodes(client, media):
    import jumpstart_zoo as jz
    from jumpstart_zoo.analysis.metrics import mean, stratified_bootstrap_ci

    ev = jz.info(PID, zoo=media["zoo"]).provenance["evaluation"]
    data = client.get(f"/api{URL}").json()
    ci = data["score"]["ci"]
    point, low, high = stratified_bootstrap_ci(np.array(ev["returns"]), mean, np.random.default_rng(0), reps=REPS)
    assert (ci["return_mean"], ci["return_low"], ci["return_high"]) == pytest.approx((point, low, high))
    span = ev["r_expert"] - ev["r_random"]
    assert ci["normalized"]["score"] == data["score"]["normalized_score"] == pytest.approx(ev["normalized_score"])
    assert ci["normalized"]["low"] == pytest.approx((low - ev["r_random"]) / span)
    assert ci["normalized"]["high"] == pytest.approx((high - ev["r_random"]) / span)
    assert ci["n_episodes"] == 2 and client.get(f"/api{URL}").json()["score"] == data["score"]  # seeded
    page = client.get(URL).text
    assert f'id="score-ci">[{ci["normalized"]["low"]:.3f}, {ci["normalized"]["high"]:.3f}]</span> over 2 episodes' in page
    [e] = data["evaluations"]  # the re-run: its own interval, its protocol by name
    assert e["protocol_name"] == "quick" and e["ci"]["n_episodes"] == 2


def test_pages_round_numbers_and_the_api_keeps_them_exact(client):
    data = client.get(f"/api{URL}").json()
    wall = data["fields"]["wall_time_s"]
    assert isinstance(wall, float) and len(repr(wall)) > 8  # exact in the JSON
    from jumpstart_site.templating import human

    page = client.get(URL).text
    assert f"<th>wall_time_s</th><td>{human(wall)}</td>" in page and repr(wall) not in page.split("<details>")[0]
    assert human(0.000312345) == "0.000312" and human(1234.5678) == "1235" and human(12.3456) == "12.3"
    assert human(0.8) == "0.8" and human(3) == "3" and human(None) == "—" and human(float("nan")) == "—"


# ---------------------------------------------------------------- videos
def test_the_page_plays_the_preview_and_the_zoos_rollout(client, media):
    folder = artifact_folder(media["zoo"], PID)
    data = client.get(f"/api{URL}").json()
    kinds = [(v["kind"], v["url"]) for v in data["videos"]]
    assert kinds == [("preview", f"{URL}/preview.mp4"), ("rollout", f"{URL}/videos/episode-0.mp4")]
    preview, rollout = data["videos"]
    assert rollout["name"] == f"videos/{PID}/episode-0.mp4" and rollout["seed"] == 0
    page = client.get(URL).text
    for v in data["videos"]:
        assert f'<video controls muted playsinline preload="metadata" src="{v["url"]}"' in page
    want = {preview["url"]: (folder / "preview.mp4").read_bytes(),
            rollout["url"]: (media["zoo"] / "videos" / PID / "episode-0.mp4").read_bytes()}
    for url, body in want.items():
        r = client.get(url)
        assert r.status_code == 200 and r.content == body and r.headers["content-type"] == "video/mp4"
        assert r.headers["accept-ranges"] == "bytes"
        assert r.headers["x-content-sha256"] == hashlib.sha256(body).hexdigest()
        assert r.headers["etag"] == f'"{hashlib.sha256(body).hexdigest()}"'
        part = client.get(url, headers={"Range": "bytes=4-11"})
        assert part.status_code == 206 and part.content == body[4:12] and part.content[:4] == b"ftyp"
        assert part.headers["content-range"] == f"bytes 4-11/{len(body)}"
        tail = client.get(url, headers={"Range": "bytes=-5"})
        assert tail.status_code == 206 and tail.content == body[-5:]
        assert client.get(url, headers={"Range": "bytes=10-"}).content == body[10:]
        bad = client.get(url, headers={"Range": f"bytes={len(body)}-"})
        assert bad.status_code == 416 and bad.headers["content-range"] == f"bytes */{len(body)}"
        assert bad.json()["error"]["type"] == "RangeNotSatisfiable"
        stale = client.get(url, headers={"Range": "bytes=0-3", "If-Range": '"other"'})
        assert stale.status_code == 200 and stale.content == body  # a changed file: all of it
        head = client.head(url)
        assert head.status_code == 200 and head.content == b"" and int(head.headers["content-length"]) == len(body)
    assert preview["sha256"] == hashlib.sha256(want[preview["url"]]).hexdigest()


def test_a_changed_preview_is_refused_and_the_page_warns(client, media):
    path = artifact_folder(media["zoo"], PID) / "preview.mp4"
    with changed(path, _flip):
        r = client.get(f"{URL}/preview.mp4")
        assert r.status_code == 500 and "IntegrityError" in r.text and str(media["zoo"]) not in r.text
        data = client.get(f"/api{URL}").json()
        assert data["integrity"] == {"ok": False, "failed": ["preview.mp4"]}
        assert [v["kind"] for v in data["videos"]] == ["rollout"]  # the changed preview is not played
        page = client.get(URL).text
        assert 'id="integrity-warning" role="alert"' in page and "<code>preview.mp4</code>: its bytes differ" in page
    assert client.get(f"/api{URL}").json()["integrity"]["ok"]


def test_a_changed_or_missing_weight_file_is_flagged_on_the_page(client, media):
    path = artifact_folder(media["zoo"], PID) / "model.safetensors"
    with changed(path, lambda p: _flip(p, at=len(p.read_bytes()) - 3)):
        assert client.get(f"{URL}/files/model.safetensors").status_code == 500
        data = client.get(f"/api{URL}").json()
        assert data["integrity"] == {"ok": False, "failed": ["model.safetensors"]}
        [f] = [f for f in data["files"] if f["name"] == "model.safetensors"]
        assert not f["verified"] and "differ from the sha256" in f["problem"]
        page = client.get(URL)
        assert page.status_code == 200 and "Verification failed." in page.text
    with changed(path, lambda p: p.unlink()):
        data = client.get(f"/api{URL}").json()
        assert data["integrity"]["failed"] == ["model.safetensors"]
        assert "missing" in next(f for f in data["files"] if f["name"] == "model.safetensors")["problem"]
    config = artifact_folder(media["zoo"], PID) / "config.json"
    with changed(config, _flip):  # the config fails: the page still renders, without it
        data = client.get(f"/api{URL}").json()
        assert data["config"] is None and data["provenance"] is None and "config.json" in data["integrity"]["failed"]
        assert "Not shown: <code>config.json</code>" in client.get(URL).text
    assert client.get(f"/api{URL}").json()["integrity"] == {"ok": True, "failed": []}


@pytest.fixture
def rollouts(media):
    """The zoo's video folder of the policy, restored after the test."""
    folder = media["zoo"] / "videos" / PID
    saved = {p.name: p.read_bytes() for p in folder.iterdir()}
    yield folder
    for p in [*folder.parent.iterdir(), *folder.iterdir()]:
        if p != folder:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    for name, data in saved.items():
        (folder / name).write_bytes(data)


def test_hostile_rollout_files_are_never_served(client, media, rollouts, tmp_path, monkeypatch):
    real = (rollouts / "episode-0.mp4").read_bytes()
    outside = tmp_path / "outside.mp4"
    outside.write_bytes(real)
    (rollouts / "episode-1.mp4").symlink_to(outside)  # a link: not listed, not served
    (rollouts / "episode-2.mp4").write_bytes(b"GIF89a" + real[6:])  # not an MP4
    os.mkfifo(rollouts / "episode-3.mp4")  # not a regular file (never opened for reading)
    (rollouts / "episode-4.mp4").mkdir()
    listed = [v["url"] for v in client.get(f"/api{URL}").json()["videos"] if v["kind"] == "rollout"]
    assert listed == [f"{URL}/videos/episode-0.mp4", f"{URL}/videos/episode-2.mp4"]
    for k, words in ((1, "a link"), (2, "not an MP4"), (3, "not a regular file"), (4, "not a regular file"),
                     (9, "not a regular file")):
        r = client.get(f"{URL}/videos/episode-{k}.mp4")
        assert r.status_code == 404 and words in r.text, (k, r.text[-400:])
        assert outside.read_bytes()[:64] not in r.content and str(tmp_path) not in r.text
    for name in ("episode-01.mp4", "..%2F..%2Fmanifests%2Fpolicies.parquet", "video.json", "episode-0.webm"):
        assert client.get(f"{URL}/videos/{name}").status_code == 404, name
    monkeypatch.setattr("jumpstart_site.zoo_files.MAX_VIDEO_BYTES", len(real) - 1)
    assert "larger than" in client.get(f"{URL}/videos/episode-0.mp4").text


def test_video_json_decides_whose_a_folder_is(client, media, rollouts):
    doc = json.loads((rollouts / "video.json").read_text())
    assert doc["policy_id"] == PID
    alias = rollouts.parent / "best"  # `run bc/.../best --video videos/bc/.../best` writes this
    shutil.copytree(rollouts, alias)
    urls = [v["url"] for v in client.get(f"/api{URL}").json()["videos"]]
    assert f"/policies/bc/{CONTINUOUS}/best/videos/episode-0.mp4" in urls
    assert client.get(f"/policies/bc/{CONTINUOUS}/best/videos/episode-0.mp4").content == \
        (rollouts / "episode-0.mp4").read_bytes()
    (alias / "video.json").unlink()  # an alias folder nobody vouches for: not this policy's
    assert not any("/best/" in v["url"] for v in client.get(f"/api{URL}").json()["videos"])
    assert client.get(f"/policies/bc/{CONTINUOUS}/best/videos/episode-0.mp4").status_code == 404
    other = {**doc, "policy_id": f"bc/{CONTINUOUS}/trial-7"}  # another policy's run: disowned
    (rollouts / "video.json").write_text(json.dumps(other))
    assert [v["kind"] for v in client.get(f"/api{URL}").json()["videos"]] == ["preview"]
    assert client.get(f"{URL}/videos/episode-0.mp4").status_code == 404
    digest = hashlib.sha256((rollouts / "episode-0.mp4").read_bytes()).hexdigest()
    listed = {**doc, "episodes": [{**doc["episodes"][0], "sha256": digest}]}
    (rollouts / "video.json").write_text(json.dumps(listed))
    assert client.get(f"{URL}/videos/episode-0.mp4").status_code == 200  # a listed sha256 that matches
    _flip(rollouts / "episode-0.mp4", at=100)
    r = client.get(f"{URL}/videos/episode-0.mp4")
    assert r.status_code == 500 and "IntegrityError" in r.text
    (rollouts / "video.json").write_text("{not json")
    assert client.get(f"{URL}/videos/episode-0.mp4").status_code == 404


def test_a_linked_video_folder_is_not_followed(client, media, rollouts, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(rollouts, elsewhere)
    alias = rollouts.parent / "best"  # the folder of an alias the policy holds, but a link
    alias.symlink_to(elsewhere, target_is_directory=True)
    assert not any("/best/" in v["url"] for v in client.get(f"/api{URL}").json()["videos"])
    r = client.get(f"/policies/bc/{CONTINUOUS}/best/videos/episode-0.mp4")
    assert r.status_code == 404 and "no rollout videos recorded" in r.text
