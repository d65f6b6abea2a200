"""Submitting a policy through the site's form in a real browser, as a new user would.

A live ``jumpstart-zoo serve --protocol demo --workers 1`` (its own zoo, store and data folder)
and Debian's Chromium: a token made with the CLI, the form filled and sent, the submission's page
reloading itself until the real worker has re-measured the policy under ``demo`` (10 episodes),
then the published policy and the results leaderboard. Screenshots under ``build/screenshots/``:
``submit``, ``submission-pending`` (when the page is caught before the job ends),
``submission-finished``, ``results`` and ``submit-refused``.
"""

import json
import re
import subprocess
import time
from pathlib import Path

import pytest
from conftest import CONTINUOUS, TINY

pytest_plugins = ["browser"]  # browser, live_site (over site_zoo, with serve_args below) and tab
pytestmark = pytest.mark.browser

SCRIPT = "<script>alert(1)</script>"
TITLE = f"my bc {SCRIPT}"
CLAIMED = 0.99
FINISH_TIMEOUT = 120.0  # seconds for the worker to verify the submission
PARTS = {"#model": "model.safetensors", "#config": "config.json", "#provenance": "provenance.json"}
#: Well-formed (``jz_`` and 43 URL-safe characters) but never issued by this site.
UNKNOWN_TOKEN = "jz_" + "A" * 43


@pytest.fixture(scope="module")
def serve_args():
    """One evaluation worker beside the site, verifying under the 10-episode ``demo`` protocol."""
    return ["--protocol", "demo", "--workers", "1"]


@pytest.fixture(scope="module")
def trained_bc(minari_dir):
    from jumpstart_zoo.train.d3rlpy_run import train

    return train("bc", CONTINUOUS, n_steps=2, seed=0, d3rlpy_kwargs=dict(TINY))


@pytest.fixture(scope="module")
def site_zoo(trained_bc, tmp_path_factory):
    """A zoo of one bc trial on the pendulum, scored 0.5 where it was trained."""
    import jumpstart_zoo as jz
    from jumpstart_zoo.train.d3rlpy_run import export_run

    base = tmp_path_factory.mktemp("browser_submit_zoo")
    published = export_run(trained_bc, base / "published", trial=0, search="random",
                           evaluation={"normalized_score": 0.5, "return_mean": 5.0, "return_std": 1.0,
                                       "protocol_id": "p-test", "returns": [5.0]})
    jz.publish([published], zoo=base / "zoo", verify=False)
    return base / "zoo"


@pytest.fixture(scope="module")
def run_to_submit(trained_bc, tmp_path_factory):
    """The files a new user would submit: a run folder as ``export_run`` writes it, and a claim."""
    from jumpstart_zoo.train.d3rlpy_run import export_run

    base = tmp_path_factory.mktemp("browser_submit_run")
    run = export_run(trained_bc, base / "run", trial=3, search="random")
    (base / "claimed.json").write_text(json.dumps({"normalized_score": CLAIMED}))
    return run, base / "claimed.json"


def _token(live_site, name: str) -> str:
    """A token made the way a maintainer makes one: ``jumpstart-zoo token create`` on the site's db."""
    from browser import EXE

    done = subprocess.run([str(EXE), "token", "create", "--name", name, "--db", live_site.db_url],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.stdout, done.stderr)
    token = done.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"jz_[A-Za-z0-9_-]{43}", token), done.stdout
    return token


def _submissions(tab) -> list:
    r = tab.page.request.get(tab.site("/api/submissions?per_page=200"))
    assert r.ok, (r.status, r.text())
    return r.json()["submissions"]


def _blobs(live_site) -> set:
    folder = live_site.data / "blobs"
    return {p.relative_to(folder) for p in folder.rglob("*") if p.is_file()} if folder.exists() else set()


def _fill_form(tab, token: str, run: Path, claimed: Path | None) -> None:
    page = tab.page
    tab.goto("/submit")
    assert page.locator("#token").get_attribute("type") == "password"
    page.fill("#token", token)
    page.fill("#title", TITLE)
    for selector, name in PARTS.items():
        page.set_input_files(selector, str(run / name))
    if claimed is not None:
        page.set_input_files("#claimed", str(claimed))


def _state(page) -> str | None:
    """``#state``'s text, or None while the page is between two of its own reloads."""
    from playwright.sync_api import Error

    try:
        return page.locator("#state").inner_text(timeout=2_000).strip()
    except Error:
        return None


def test_a_new_user_submits_through_the_form_and_the_policy_is_verified(tab, live_site, run_to_submit):
    page = tab.page
    run, claimed = run_to_submit
    token = _token(live_site, "new-user")
    _fill_form(tab, token, run, claimed)
    tab.screenshot("submit")
    with page.expect_navigation(url=re.compile(r"/submissions/\d+$")) as nav:
        page.click("#send")
    assert nav.value is not None and nav.value.status == 200, live_site.log_tail()
    assert nav.value.request.redirected_from is not None  # the POST's 303
    assert nav.value.request.redirected_from.response().status == 303
    sub_id = int(page.url.rsplit("/", 1)[1])
    pid = f"bc/{CONTINUOUS}/sub-{sub_id}"

    # the title is shown as text, character for character, and no element was made of it
    assert page.locator("h1").inner_text() == f"Submission {sub_id}: {TITLE}"
    assert page.evaluate("document.scripts.length") == 0
    assert page.locator("#claimed").inner_text() == f"{CLAIMED:.3f}"

    # the page reloads itself (meta refresh) until the job ends: count its own navigations
    loads = []
    page.on("load", lambda: loads.append(time.monotonic()))
    states = [_state(page)]
    if states[0] in ("PENDING", "RUNNING"):
        assert page.locator("meta[http-equiv=refresh]").get_attribute("content") == "2"
        assert page.locator("#tier").inner_text() == "claimed"
        assert page.locator("#verified").inner_text() == "—"
        tab.screenshot("submission-pending")
    deadline = time.monotonic() + FINISH_TIMEOUT
    while states[-1] not in ("FINISHED", "FAILED"):
        assert time.monotonic() < deadline, (f"still {states[-1]} after {FINISH_TIMEOUT:.0f} s; "
                                             f"states seen {states}:\n{live_site.log_tail()}")
        page.wait_for_timeout(500)
        state = _state(page)
        if state is not None and state != states[-1]:
            states.append(state)
    if states[-1] == "FAILED":
        pytest.fail(f"the job FAILED: {page.locator('#reason').inner_text()}\n{live_site.log_tail()}")
    assert states in (["FINISHED"], ["PENDING", "FINISHED"], ["RUNNING", "FINISHED"],
                      ["PENDING", "RUNNING", "FINISHED"]), states
    if len(states) > 1:
        assert loads, "the page never reloaded itself while its job ran"
    page.wait_for_load_state("load")
    assert page.locator("meta[http-equiv=refresh]").count() == 0  # a finished job's page stays put
    reason = page.locator("#reason").inner_text()
    assert "verified under demo" in reason, reason
    assert page.locator("#tier").inner_text() == "verified"
    assert page.locator("#claimed").inner_text() == f"{CLAIMED:.3f}"
    verified = page.locator("#verified").inner_text()
    assert re.fullmatch(r"-?\d+\.\d{3}", verified), verified
    assert float(verified) != CLAIMED  # the measured score, never the claim
    api = tab.page.request.get(tab.site(f"/api/submissions/{sub_id}")).json()
    assert api["tier"] == "verified" and api["policy_id"] == pid
    assert verified == f"{api['verified_score']:.3f}"
    assert [r["n_episodes"] for r in api["results"]] == [10]  # the demo protocol's episodes
    assert page.locator("h1").inner_text() == f"Submission {sub_id}: {TITLE}"
    assert page.evaluate("document.scripts.length") == 0
    tab.screenshot("submission-finished")

    # the published policy: its page works and says verified
    link = page.locator("#policy-link")
    assert link.inner_text() == pid
    with page.expect_navigation() as nav:
        link.click()
    assert nav.value.status == 200, (nav.value.status, live_site.log_tail())
    assert page.url == tab.site(f"/policies/{pid}")
    assert page.locator("h1").inner_text() == pid
    assert page.locator("#tier").inner_text() == "verified"
    tab.screenshot("submission-policy")

    # the results leaderboard: a verified row for it, with the measured score
    tab.goto("/results")
    rows = page.locator("#results tbody tr", has=page.get_by_role("link", name=pid, exact=True))
    assert rows.count() == 1, page.locator("#results").inner_text()
    assert rows.locator("td.tier").inner_text() == "verified"
    assert verified in rows.inner_text()
    tab.screenshot("results")
    # and the list of submissions
    tab.goto("/submissions")
    row = page.locator("#submissions tbody tr", has=page.get_by_role("link", name=pid, exact=True))
    assert row.count() == 1 and row.locator("td.tier").inner_text() == "verified"
    assert TITLE in row.inner_text() and page.evaluate("document.scripts.length") == 0
    assert tab.dialogs == [], tab.dialogs
    tab.assert_clean()


def test_a_wrong_token_shows_a_401_page_and_stores_nothing(tab, live_site, run_to_submit):
    page = tab.page
    run, claimed = run_to_submit
    _token(live_site, "someone-else")  # the site has tokens; just not this one
    before, blobs = _submissions(tab), _blobs(live_site)
    _fill_form(tab, UNKNOWN_TOKEN, run, claimed)
    with page.expect_navigation() as nav:
        page.click("#send")
    assert nav.value.status == 401, (nav.value.status, live_site.log_tail())
    assert page.url == tab.site("/submit")
    assert page.locator("h1").inner_text() == "401"
    message = page.locator("p.error")
    assert message.count() == 1
    text = message.inner_text()
    assert "\n" not in text and "unknown or revoked token" in text, text
    assert UNKNOWN_TOKEN not in page.content()  # the token is never echoed back
    tab.screenshot("submit-refused")
    assert _submissions(tab) == before and _blobs(live_site) == blobs
    assert not [p for p in (live_site.data / "tmp").glob("*") if p.is_file()], "upload left behind"
    # the one refused request is the page itself; nothing else went wrong
    assert tab.http_errors == [f"401 {tab.site('/submit')}"], tab.http_errors
    tab.http_errors.clear()
    tab.console_errors[:] = [e for e in tab.console_errors
                             if not ("status of 401" in e and e.endswith(f"({tab.site('/submit')})"))]
    tab.assert_clean()
