"""The holes an attacker found in the site (issue 22), each attack run against a real ``serve``.

Every test talks over TCP to ``jumpstart-zoo serve`` processes (``--workers 0``), on SQLite and,
for the hourly limit, on a real PostgreSQL server (``tests/pg_server.py``):

1. 30 concurrent submissions of a 20-an-hour token: exactly 20 accepted, 10 refused with 429 and
   ``Retry-After``, nothing of the refused ones stored — on both databases.
2. An upload with a made-up token is refused (401) after the server read its first chunk: the
   form's token field precedes its files and is checked before a file byte is kept; nothing
   reaches ``site-data/tmp``, and the server stops receiving (``Connection: close``).
3. Ids of 2**63 and more in every id route: 404 in the site's error format, not a 500.
4. A safetensors header with shape ``[0, 2**39-1, 2**39-1]``: 422, not a 500.
5. ``/api/claimed-scores``: rate-limited, deduplicated (also when posted at once), and listed
   below verified and imported results everywhere.
8. HEAD answers like GET without a body; 429 carries ``Retry-After``; 401 ``WWW-Authenticate``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from conftest import CONTINUOUS, reweighted_run, site_world, stop_process

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
BIG = 2**63
BOUNDARY = "jzattackboundary"
MADE_UP = "jz_" + "A" * 43  # well-formed, unknown to the site
CHALLENGE = 'Bearer realm="jumpstart-zoo"'


# ----------------------------------------------------------------- a real server
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Live:
    """A running ``jumpstart-zoo serve``: base URL, port, store URL, data folder."""

    def __init__(self, url: str, port: int, db_url: str, data: Path, log: Path):
        self.url, self.port, self.db_url, self.data, self.log = url, port, db_url, data, log

    def __call__(self, path: str) -> str:
        return self.url + path

    def tmp_files(self) -> list[Path]:
        tmp = self.data / "tmp"
        return [p for p in tmp.rglob("*") if p.is_file()] if tmp.exists() else []

    def token(self, name: str, rate: int = 1000, maintainer: bool = False) -> str:
        from jumpstart_site.auth import create_token
        from jumpstart_site.store import open_store

        engine = open_store(self.db_url)
        try:
            return create_token(engine, name, rate_per_hour=rate, maintainer=maintainer)
        finally:
            engine.dispose()


@contextlib.contextmanager
def serve(zoo: Path, folder: Path, db_url: str) -> Iterator[Live]:
    """``jumpstart-zoo serve`` over ``zoo`` with its store at ``db_url``, until the block ends."""
    folder.mkdir(parents=True, exist_ok=True)
    port, data, log = _free_port(), folder / "data", folder / "server.log"
    env = {**os.environ, "JUMPSTART_ZOO_HOME": str(folder / "home"), "HF_HUB_OFFLINE": "1"}
    with open(log, "wb") as out:
        proc = subprocess.Popen([EXE, "serve", "--zoo", str(zoo), "--db", db_url, "--data", str(data),
                                 "--host", "127.0.0.1", "--port", str(port), "--workers", "0",
                                 "--protocol", "demo"],
                                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    live = Live(f"http://127.0.0.1:{port}", port, db_url, data, log)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(live("/api/submissions"), timeout=10).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
            assert time.monotonic() < deadline, "serve did not answer within 120 s"
            time.sleep(0.3)
        yield live
    finally:
        stop_process(proc)


@pytest.fixture(scope="module")
def world(minari_dir, tmp_path_factory):
    """A zoo with one published bc trial, a run to submit and 31 distinct copies of it."""
    world = site_world(tmp_path_factory.mktemp("attacks"))
    world["copies"] = [reweighted_run(world["run"], world["base"] / f"copy{i}", 1.0 + (i + 1) / 64)
                       for i in range(31)]
    return world


@pytest.fixture(scope="module")
def site(world, tmp_path_factory) -> Iterator[Live]:
    """The site over the world's zoo on SQLite, one server for the module."""
    folder = tmp_path_factory.mktemp("attacks_site")
    with serve(world["zoo"], folder, f"sqlite:///{folder / 'site.db'}") as live:
        yield live


def _parts(run: Path) -> dict:
    return {name: (name, (run / name).read_bytes(), "application/octet-stream")
            for name in ("model.safetensors", "config.json", "provenance.json")}


def _bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def _error(r: httpx.Response, status: int, kind: str) -> str:
    """Assert the site's JSON error format; return its message."""
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["type"] == kind, err
    return err["message"]


def _count(db_url: str, sql: str) -> int:
    from sqlalchemy import create_engine, text

    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return int(conn.execute(text(sql)).scalar_one())
    finally:
        engine.dispose()


def _blob_names(live: Live) -> set[str]:
    root = live.data / "blobs"
    return {p.name for p in root.rglob("*") if p.is_file()} if root.exists() else set()


# ----------------------------------------------------------------- 1. the hourly limit, atomically
def _thirty_at_once(live: Live, copies: list[Path], token: str) -> list[httpx.Response]:
    results: list = [None] * 30
    start = threading.Barrier(30)

    def post(i: int) -> None:
        files = _parts(copies[i])
        with httpx.Client(timeout=300) as h:
            start.wait()
            results[i] = h.post(live("/api/submissions"), files=files, headers=_bearer(token))

    threads = [threading.Thread(target=post, args=(i,)) for i in range(30)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def _check_exactly_twenty(live: Live, world: dict, results: list[httpx.Response], name: str) -> None:
    codes = sorted(r.status_code for r in results)
    assert codes == [201] * 20 + [429] * 10, [(r.status_code, r.text[:200]) for r in results]
    for r in results:
        if r.status_code == 429:
            assert "20 submissions per hour" in _error(r, 429, "RateLimited")
            assert 1 <= int(r.headers["Retry-After"]) <= 3600, r.headers
    assert len({r.json()["submission_id"] for r in results if r.status_code == 201}) == 20
    assert _count(live.db_url, "SELECT count(*) FROM submissions s JOIN tokens t ON s.token_id = t.id "
                               f"WHERE t.name = '{name}'") == 20
    refused = {hashlib.sha256((world["copies"][i] / "model.safetensors").read_bytes()).hexdigest()
               for i, r in enumerate(results) if r.status_code == 429}
    assert refused and not refused & _blob_names(live)  # nothing of a refused submission was stored
    assert live.tmp_files() == []


def test_thirty_concurrent_submissions_of_a_20_an_hour_token_accept_exactly_20_on_sqlite(site, world):
    token = site.token("burst-sqlite", rate=20)
    results = _thirty_at_once(site, world["copies"], token)
    _check_exactly_twenty(site, world, results, "burst-sqlite")
    # the 31st, later and alone, is refused before its body is read, with the same header
    r = httpx.post(site("/api/submissions"), files=_parts(world["copies"][30]), headers=_bearer(token))
    assert "per hour" in _error(r, 429, "RateLimited") and int(r.headers["Retry-After"]) >= 1


def test_thirty_concurrent_submissions_of_a_20_an_hour_token_accept_exactly_20_on_postgresql(
        world, postgres_url, tmp_path):
    with serve(world["zoo"], tmp_path / "pg_site", postgres_url) as live:
        token = live.token("burst-pg", rate=20)
        results = _thirty_at_once(live, world["copies"], token)
        _check_exactly_twenty(live, world, results, "burst-pg")


def test_retry_after_is_when_the_window_frees_a_use_and_a_revoked_token_is_refused(tmp_path):
    """The limit's arithmetic on a store (no server): also after a maintainer lowered the rate."""
    import datetime as dt

    from sqlalchemy import update
    from sqlalchemy.orm import Session

    from jumpstart_site.auth import authenticate, check_rate, create_token, hold_quota, revoke_token
    from jumpstart_site.errors import RateLimited, Unauthorized
    from jumpstart_site.store import Submission, Token, open_store

    engine = open_store(f"sqlite:///{tmp_path / 'site.db'}")
    secret = create_token(engine, "t", rate_per_hour=5)
    token = authenticate(engine, secret)
    now = dt.datetime(2026, 12, 20, 12, 0, tzinfo=dt.UTC)
    with Session(engine) as s, s.begin():
        for i, minutes in enumerate([50, 40, 30, 20, 10, 70]):  # the last one is outside the window
            s.add(Submission(token_id=token.id, algorithm="bc", dataset="x", model_sha256=f"{i:064x}",
                             model_size=1, config_sha256="b" * 64, provenance_sha256="c" * 64,
                             created_at=now - dt.timedelta(minutes=minutes)))
    with Session(engine) as s, pytest.raises(RateLimited) as info:  # 5 of 5: the oldest leaves first
        check_rate(s, token, now)
    assert info.value.retry_after_s == 10 * 60
    with Session(engine) as s, s.begin():
        s.execute(update(Token).where(Token.id == token.id).values(rate_per_hour=2))
    with Session(engine) as s, s.begin(), pytest.raises(RateLimited) as info:
        hold_quota(s, token, now)  # the row's limit, read under the lock: 2; four must leave
    assert info.value.limit == 2 and info.value.retry_after_s == 40 * 60
    assert revoke_token(engine, secret)
    with Session(engine) as s, s.begin(), pytest.raises(Unauthorized):
        hold_quota(s, token, now)  # revoked after it was authenticated: refused at the insert
    engine.dispose()


# ----------------------------------------------------------------- 2. authenticate before the body
def _part(name: str, value: bytes, filename: str | None = None) -> bytes:
    disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
    return f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + value + b"\r\n"


def _head(method: str, path: str, port: int, length: int, extra: str = "") -> bytes:
    return (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
            f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\nContent-Length: {length}\r\n"
            f"{extra}\r\n").encode()


def _read_head(sock: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """Read a response's status line and headers (the server must answer within 60 s)."""
    sock.settimeout(60)
    data = b""
    while b"\r\n\r\n" not in data:
        got = sock.recv(65536)
        assert got, f"the server closed the connection without answering: {data!r}"
        data += got
    head, _, rest = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, rest


def _read_to_close(sock: socket.socket, rest: bytes) -> bytes:
    while True:
        try:
            got = sock.recv(65536)
        except ConnectionResetError:
            return rest
        if not got:
            return rest
        rest += got


#: The form's fields as a browser sends them (csrf, token, title), then the file part's headers
#: and its first 8 KiB: what an attacker with a made-up token sends first.
FORM_PREFIX = (_part("csrf", b"forged-csrf") + _part("token", MADE_UP.encode()) + _part("title", b"t")
               + f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="model.safetensors"; '
                 f'filename="model.safetensors"\r\n\r\n'.encode() + b"\0" * 8192)


def test_a_form_post_with_a_made_up_token_is_answered_401_after_its_first_chunk(site):
    """250 MB announced, 8 KiB of the file sent: the 401 comes anyway, and nothing is on disk."""
    length = 250_000_000
    with socket.create_connection(("127.0.0.1", site.port)) as sock:
        sock.sendall(_head("POST", "/submit", site.port, length, "Cookie: jz_csrf=forged-csrf\r\n")
                     + FORM_PREFIX)
        # nothing more is sent: a server that waited for the body would never answer
        status, headers, rest = _read_head(sock)
        assert status == 401 and headers["www-authenticate"] == CHALLENGE, (status, headers)
        assert headers["connection"] == "close"
        assert site.tmp_files() == []  # during the request: its body is 250 MB short
        page = _read_to_close(sock, rest).decode()
        assert "unknown or revoked token" in page and MADE_UP not in page


def test_four_250_mb_form_posts_with_a_made_up_token_are_not_read(site):
    """The auditor's attack: the server stops reading; the client could push at most socket buffers."""
    chunk = b"\0" * 2**20
    total = len(FORM_PREFIX) + 250 * len(chunk)
    for _ in range(4):
        pulled = 0

        def body() -> Iterator[bytes]:
            nonlocal pulled
            for piece in (FORM_PREFIX, *([chunk] * 250)):
                pulled += len(piece)
                yield piece

        headers = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}",
                   "Content-Length": str(total), "Cookie": "jz_csrf=forged-csrf"}
        # the server answers and closes; httpx reads the answer when its write fails
        r = httpx.post(site("/submit"), content=body(), headers=headers, timeout=120)
        assert r.status_code == 401 and r.headers["www-authenticate"] == CHALLENGE
        assert r.headers["connection"] == "close"
        # what the client could push into the two sockets' buffers (~5 MiB here), not 250 MB
        assert pulled < 64 * 2**20, f"{pulled} bytes pulled of {total}: the server kept reading"
        assert site.tmp_files() == []


def test_the_form_refuses_a_token_sent_after_its_files_and_accepts_one_sent_before(site, world):
    with httpx.Client(base_url=site.url, timeout=120) as h:
        page = h.get("/submit")
        csrf = page.cookies["jz_csrf"]
        token = site.token("form-user")
        files = [(n, (v[0], v[1])) for n, v in _parts(world["copies"][0]).items()]
        body = (_part("csrf", csrf.encode())
                + b"".join(_part(n, v[1], v[0]) for n, v in files)
                + _part("token", token.encode()) + f"--{BOUNDARY}--\r\n".encode())
        late = h.post("/submit", content=body,
                      headers={"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"})
        assert late.status_code == 401 and "before its files" in late.text
        assert late.headers["www-authenticate"] == CHALLENGE and site.tmp_files() == []
        # httpx sends the data fields (csrf, token) before the files, as a browser sends the form
        ok = h.post("/submit", data={"csrf": csrf, "token": token}, files=files, follow_redirects=False)
        assert ok.status_code == 303 and ok.headers["location"].startswith("/submissions/"), ok.text


def test_the_api_refuses_a_made_up_bearer_token_before_reading_the_body(site):
    with socket.create_connection(("127.0.0.1", site.port)) as sock:
        sock.sendall(_head("POST", "/api/submissions", site.port, 250_000_000,
                           f"Authorization: Bearer {MADE_UP}\r\n"))  # headers only, no body byte
        status, headers, rest = _read_head(sock)
        assert status == 401 and headers["www-authenticate"] == CHALLENGE
        assert headers["connection"] == "close"
        assert json.loads(_read_to_close(sock, rest))["error"]["type"] == "Unauthorized"


# ----------------------------------------------------------------- 3. ids past 64 bits
@pytest.mark.parametrize("value", [BIG, 2**64, 10**30, 0])
def test_ids_out_of_range_are_404_in_the_sites_error_format(site, value):
    maintainer = site.token(f"maria-{value}", maintainer=True)
    assert "ids are integers from 1" in _error(httpx.get(site(f"/api/submissions/{value}")), 404, "NotFound")
    page = httpx.get(site(f"/submissions/{value}"))
    assert page.status_code == 404 and "text/html" in page.headers["content-type"]
    assert "ids are integers from 1" in page.text
    flag = httpx.post(site(f"/api/results/{value}/flag"), json={"reason": "x"}, headers=_bearer(maintainer))
    _error(flag, 404, "NotFound")
    rerun = httpx.post(site(f"/api/submissions/{value}/rerun"), headers=_bearer(maintainer))
    _error(rerun, 404, "NotFound")
    # the largest id that can exist names nothing either: 404 too, from the query
    assert httpx.get(site(f"/api/submissions/{BIG - 1}")).status_code == 404


# ----------------------------------------------------------------- 4. shapes past torch's strides
def _header_file(header: dict, data_len: int) -> bytes:
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + b"\0" * data_len


@pytest.mark.parametrize(("shape", "needle"), [
    ([0, 2**39 - 1, 2**39 - 1], "ints in 0.."),  # the auditor's: no elements, strides past 2**63
    ([0, 2**32, 2**32], "multiply to more than"),  # each dimension in bounds, the strides not
    ([2**20, 2**20, 2**20], "multiply to more than"),
    ([2**41], "ints in 0..")])
def test_a_header_with_shapes_torch_cannot_stride_is_422(site, world, shape, needle):
    config = (world["run"] / "config.json").read_bytes()
    header = {"__metadata__": {"config_sha256": hashlib.sha256(config).hexdigest()},
              "w": {"dtype": "F32", "shape": shape, "data_offsets": [0, 0]}}
    files = _parts(world["run"])
    files["model.safetensors"] = ("model.safetensors", _header_file(header, 0), "application/octet-stream")
    r = httpx.post(site("/api/submissions"), files=files, headers=_bearer(site.token(f"s-{shape[-1]}")))
    assert needle in _error(r, 422, "InvalidSubmission")
    assert site.tmp_files() == []


def test_any_failure_of_the_shape_check_is_an_invalid_submission(world):
    """The second line of defence: what torch or a backend raises becomes a 422, never a 500."""
    from jumpstart_site.errors import InvalidSubmission
    from jumpstart_site.submissions.safetensors_header import TensorInfo
    from jumpstart_site.submissions.service import _check_shapes

    config = json.loads((world["run"] / "config.json").read_text())
    with pytest.raises(InvalidSubmission, match="could not be checked"):  # past the header's bounds
        _check_shapes(config, [TensorInfo("w", "F32", (0, 2**39 - 1, 2**39 - 1), 0, 0)])
    with pytest.raises(InvalidSubmission, match="model.safetensors"):
        _check_shapes({**config, "backend": "d3rlpy", "hyperparameters": None}, [])


# ----------------------------------------------------------------- 5. claimed scores
def _claim(live: Live, token: str, rows: str) -> httpx.Response:
    csv = f"dataset,algorithm,score\n{rows}".encode()
    return httpx.post(live("/api/claimed-scores"), files={"scores.csv": ("scores.csv", csv, "text/csv")},
                      headers=_bearer(token), timeout=60)


def test_claimed_scores_share_the_tokens_hourly_limit(site, world, tmp_path):
    token = site.token("claimer", rate=3)
    assert _claim(site, token, f"{CONTINUOUS},algo-a,0.1\n").status_code == 201
    assert _claim(site, token, f"{CONTINUOUS},algo-b,0.2\n").status_code == 201
    fresh = reweighted_run(world["run"], tmp_path / "fresh", 3.21)  # never submitted before
    sub = httpx.post(site("/api/submissions"), files=_parts(fresh), headers=_bearer(token), timeout=120)
    assert sub.status_code == 201, sub.text  # a submission uses the same hourly budget
    over = _claim(site, token, f"{CONTINUOUS},algo-c,0.3\n")
    assert "3 submissions per hour" in _error(over, 429, "RateLimited")
    assert 1 <= int(over.headers["Retry-After"]) <= 3600
    assert _count(site.db_url, "SELECT count(*) FROM verified_results WHERE algorithm = 'algo-c'") == 0


def test_the_same_claim_is_stored_once_also_when_posted_at_once(site):
    token = site.token("repeater", rate=100)
    rows = f"{CONTINUOUS},spam,999999\n"
    answers: list = [None] * 5

    def post(i: int) -> None:
        answers[i] = _claim(site, token, rows)

    threads = [threading.Thread(target=post, args=(i,)) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(a.status_code for a in answers) == [200] * 4 + [201], [a.text for a in answers]
    assert len({a.json()["ids"][0] for a in answers}) == 1
    assert _count(site.db_url, "SELECT count(*) FROM verified_results WHERE algorithm = 'spam'") == 1
    assert _count(site.db_url, "SELECT count(*) FROM claim_uploads u JOIN tokens t ON u.token_id = t.id "
                               "WHERE t.name = 'repeater'") == 1  # repeats did not use the limit
    # a table with one new row and one old: the new one stored, both ids returned
    both = _claim(site, token, f"{rows}{CONTINUOUS},spam2,0.5\n")
    assert both.status_code == 201 and both.json()["stored"] == 1 and both.json()["duplicates"] == 1
    assert both.json()["ids"][0] == answers[0].json()["ids"][0]


def test_no_claimed_score_is_listed_above_a_verified_or_imported_one(site):
    from sqlalchemy.orm import Session

    from jumpstart_site.store import Tier, VerifiedResult, open_store

    engine = open_store(site.db_url)  # what a worker and the study's importer write
    with Session(engine) as s, s.begin():
        s.add_all([VerifiedResult(algorithm="bc", dataset=CONTINUOUS, protocol_id="demo",
                                  tier=Tier.VERIFIED, normalized_score=0.41),
                   VerifiedResult(algorithm="iql", dataset=CONTINUOUS, protocol_id="study",
                                  tier=Tier.IMPORTED, normalized_score=0.37)])
    engine.dispose()
    for i in range(3):  # three tokens, three claims far above everything measured
        assert _claim(site, site.token(f"boaster-{i}"), f"{CONTINUOUS},boast{i},{999999 - i}\n").status_code == 201
    for url in (f"/api/results?dataset={CONTINUOUS}", "/api/results", f"/api/datasets/{CONTINUOUS}"):
        tiers = [r["tier"] for r in httpx.get(site(url), timeout=60).json()["results"]]
        assert "claimed" in tiers and "verified" in tiers and "imported" in tiers, url
        assert tiers == sorted(tiers, key=["verified", "imported", "claimed"].index), (url, tiers)
    page = httpx.get(site(f"/datasets/{CONTINUOUS}"), timeout=60).text
    cells = [c.split("<", 1)[0] for c in page.split('<td class="tier">')[1:]]
    assert cells and cells == sorted(cells, key=["verified", "imported", "claimed"].index), cells


# ----------------------------------------------------------------- 8. HEAD, Retry-After, WWW-Authenticate
def _raw_head(live: Live, path: str) -> tuple[int, dict[str, str], bytes]:
    """A HEAD over a socket, the connection closed after it: every byte after the headers is a body."""
    with socket.create_connection(("127.0.0.1", live.port)) as sock:
        sock.sendall(f"HEAD {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
        status, headers, rest = _read_head(sock)
        return status, headers, _read_to_close(sock, rest)


def test_head_answers_like_get_without_a_body(site):
    policy = httpx.get(site("/api/search"), timeout=60).json()["rows"][0]["url"]
    paths = ["/", f"/datasets/{CONTINUOUS}", policy, f"{policy}/files/model.safetensors",
             f"{policy}/files/config.json", "/static/site.css", "/api/home", "/submissions", "/results",
             "/no-such-page", f"/api/submissions/{BIG}"]
    for path in paths:
        get = httpx.get(site(path), timeout=60)
        status, headers, body = _raw_head(site, path)
        assert status == get.status_code, path
        assert body == b"", (path, body[:80])
        for key in ("content-length", "content-type", "x-content-sha256", "x-policy-id",
                    "content-disposition", "content-security-policy"):
            assert headers.get(key) == get.headers.get(key), (path, key)
    assert httpx.get(site(f"{policy}/files/model.safetensors")).headers["x-content-sha256"]
    # a route without GET answers HEAD as it answers GET: 405
    assert _raw_head(site, "/api/claimed-scores")[0] == httpx.get(site("/api/claimed-scores")).status_code == 405


def test_every_401_carries_www_authenticate(site):
    csv = {"scores.csv": ("scores.csv", b"dataset,algorithm,score\n", "text/csv")}
    for r in (httpx.post(site("/api/submissions"), files=csv),
              httpx.post(site("/api/submissions"), files=csv, headers=_bearer(MADE_UP)),
              httpx.post(site("/api/submissions"), files=csv, headers={"Authorization": "Basic x"}),
              httpx.post(site("/api/claimed-scores"), files=csv),
              httpx.post(site("/api/results/1/flag"), json={"reason": "x"}),
              httpx.post(site("/api/submissions/1/rerun"), headers=_bearer(MADE_UP))):
        _error(r, 401, "Unauthorized")
        assert r.headers["www-authenticate"] == CHALLENGE
