"""The site in a real headless browser: a live ``jumpstart-zoo serve`` process, Debian's Chromium.

Each flow clicks and types as a visitor would, and fails on any dialog, console error, script
error, failed request or HTTP error the pages cause. Every page visited is saved as a
full-page screenshot under ``build/screenshots/`` (``docs/site-home.png`` is a copy of
``home.png``).
"""

import hashlib
import re
from pathlib import Path

import pytest
from conftest import CONTINUOUS, artifact_folder
from test_site import MEDIA_PID, SCRIPT, publish_site_zoo

pytest_plugins = ["browser"]  # the fixtures browser, live_site (over site_zoo below) and tab
pytestmark = pytest.mark.browser

HOSTILE = f"bc/{CONTINUOUS}/trial-99"


@pytest.fixture(scope="module")
def site_zoo(minari_dir, tmp_path_factory):
    """bc and iql on the pendulum, bc on CartPole, one hostile trial (10 policies, 9 scored); the
    pendulum's strongest baseline with a preview and a rollout the harness recorded."""
    return publish_site_zoo(tmp_path_factory.mktemp("browser_zoo"), media=True)


def _cells(page, selector="main table"):
    """The text of every body cell of the first table matching ``selector``, row by row."""
    return page.eval_on_selector(
        selector, "t => [...t.tBodies[0].rows].map(r => [...r.cells].map(c => c.innerText.trim()))")


def _leaderboard(page):
    header = page.locator("#leaderboard thead th").first.inner_text().strip()
    return header, [tuple(row[:4]) for row in _cells(page, "#leaderboard")]


def _api(tab, path):
    r = tab.page.request.get(tab.site(path))
    assert r.ok, (path, r.status, r.text())
    return r.json()


def _api_board(data):
    return [(r["group"], r["algorithm"], str(r["n_datasets"]), f"{r['iqm']:.3f}") for r in data["leaderboard"]]


def test_home_shows_the_counts_and_the_leaderboard(tab):
    page = tab.page
    tab.goto("/")
    assert page.title() == "JumpStart Zoo"
    counts = page.locator("p.counts").inner_text()
    for words in ("10 policies", "2 datasets", "2 algorithms", "9 evaluated policies"):
        assert words in counts, counts
    header, rows = _leaderboard(page)
    assert header == "action_space"
    assert {(g, a) for g, a, _, _ in rows} == {("continuous", "bc"), ("continuous", "iql"), ("discrete", "bc")}
    # top 25% of bc's 5 pendulum trials (0.2, 0.9, 0.5, 0.7, 0.05): mean(0.9, 0.7)
    assert ("continuous", "bc", "1", "0.800") in rows
    assert rows == _api_board(_api(tab, "/api/home"))  # the page shows what /api says, in order
    assert page.locator("p >> b", has_text="action_space").count() == 1  # the current grouping, bold
    datasets = [row[0] for row in _cells(page, "#datasets")]
    assert datasets == sorted(d["dataset"] for d in _api(tab, "/api/home")["datasets"])
    assert [row[0] for row in _cells(page, "#algorithms")] == ["bc", "iql"]
    plot = page.locator("img.plot")
    assert "group=action_space" in plot.get_attribute("src")
    assert plot.evaluate("i => i.complete && i.naturalWidth > 0"), "the leaderboard plot did not load"
    tab.screenshot("home")
    tab.assert_clean()


def test_switching_the_grouping_changes_the_table(tab):
    page = tab.page
    tab.goto("/")
    before = _leaderboard(page)
    page.get_by_role("link", name="collection", exact=True).click()
    page.wait_for_url(re.compile(r"/\?group=collection$"))
    header, rows = _leaderboard(page)
    assert header == "collection" and (header, rows) != before
    assert {g for g, *_ in rows} == {"Demo"} and {a for _, a, *_ in rows} == {"bc", "iql"}
    assert rows == _api_board(_api(tab, "/api/home?group=collection"))
    assert page.get_by_role("link", name="collection", exact=True).count() == 0  # now bold text
    assert page.get_by_role("link", name="action_space", exact=True).count() == 1
    plot = page.locator("img.plot")
    assert "group=collection" in plot.get_attribute("src")
    assert plot.evaluate("i => i.complete && i.naturalWidth > 0")
    tab.screenshot("home-collection")
    tab.assert_clean()


def test_search_filters_by_algorithm_and_leads_to_the_policy(tab, site_zoo):
    import jumpstart_zoo as jz

    page = tab.page
    tab.goto("/search")
    assert "10 policies" in page.locator("main > p").first.inner_text()
    page.select_option("select[name=algorithm]", "iql")
    with page.expect_navigation():
        page.get_by_role("button", name="Search").click()
    assert "algorithm=iql" in page.url
    assert page.locator("select[name=algorithm]").input_value() == "iql"  # the form keeps the choice
    assert "3 policies · page 1 of 1" in page.locator("main > p").first.inner_text()
    ids = [row[0] for row in _cells(page)]
    assert ids == list(jz.list_policies(zoo=site_zoo, algorithm="iql")["policy_id"])
    assert ids[0] == f"iql/{CONTINUOUS}/trial-1" and all(i.startswith("iql/") for i in ids)
    tab.screenshot("search")
    with page.expect_navigation():
        page.get_by_role("link", name=ids[0], exact=True).click()
    assert page.url.endswith(f"/policies/{ids[0]}")
    assert page.locator("h1").inner_text() == ids[0]
    tab.assert_clean()


def test_the_model_download_matches_the_shown_and_the_manifests_sha256(tab, site_zoo):
    import jumpstart_zoo as jz

    pid = f"iql/{CONTINUOUS}/trial-1"
    page = tab.page
    tab.goto(f"/policies/{pid}")
    row = page.locator("main table tbody tr", has=page.get_by_role("link", name="model.safetensors"))
    shown = row.locator("code").inner_text().strip()
    assert re.fullmatch(r"[0-9a-f]{64}", shown), shown
    tab.screenshot("policy")
    with page.expect_download() as info:
        row.get_by_role("link", name="model.safetensors").click()
    download = info.value
    assert download.failure() is None and download.suggested_filename == "model.safetensors"
    data = Path(download.path()).read_bytes()
    got = hashlib.sha256(data).hexdigest()
    manifest = jz.Registry(site_zoo).resolve(pid)
    assert got == shown == manifest["model_sha256"]
    assert len(data) == manifest["model_size"] == int(row.locator("td").nth(2).inner_text())
    assert data == (artifact_folder(site_zoo, pid) / "model.safetensors").read_bytes()
    # a download is an aborted navigation to Chromium: that one "failure" is expected
    aborted = f"{tab.site(f'/policies/{pid}/files/model.safetensors')}: net::ERR_ABORTED"
    tab.failed_requests[:] = [f for f in tab.failed_requests if f != aborted]
    tab.assert_clean()


def test_script_text_in_a_hyperparameter_is_shown_escaped_and_never_runs(tab):
    page = tab.page
    tab.goto(f"/policies/{HOSTILE}")
    note = page.locator("table.kv tr", has=page.locator("th", has_text=re.compile(r"^note$")))
    assert note.locator("td").inner_text() == SCRIPT  # shown as text, character for character
    assert SCRIPT in page.locator("pre.card").inner_text()  # the model card too
    assert page.evaluate("document.scripts.length") == 0  # no element was made of it
    tab.screenshot("policy-hostile")
    for path in (f"/datasets/{CONTINUOUS}", "/search?sort=score&order=asc"):
        tab.goto(path)
        assert page.evaluate("document.scripts.length") == 0, path
    assert page.locator("main table tbody tr").first.locator("a").inner_text() == HOSTILE
    assert tab.dialogs == [], tab.dialogs
    tab.assert_clean()
    page.evaluate("alert('probe')")  # the watcher works: a real alert is seen
    assert tab.dialogs == ["alert: probe"]


def test_the_dataset_page_renders_cleanly(tab, site_zoo):
    import jumpstart_zoo as jz

    page = tab.page
    tab.goto(f"/datasets/{CONTINUOUS}")
    assert page.locator("h1").inner_text() == CONTINUOUS
    assert page.locator("section.algo h2").all_inner_texts() == ["bc", "iql"]
    bc = page.locator("section.algo", has=page.locator("h2", has_text=re.compile(r"^bc$")))
    assert "0.800" in bc.locator("p").first.inner_text()  # dataset-level score
    best = bc.locator("tbody tr").first
    assert best.locator("td").first.inner_text() == "best"
    assert best.locator("a").inner_text() == f"bc/{CONTINUOUS}/trial-1"
    assert "retrain-p95 --algorithm bc" in bc.inner_text()
    tab.screenshot("dataset")
    with page.expect_navigation():
        page.get_by_role("link", name="All policies on this dataset").click()
    want = list(jz.list_policies(zoo=site_zoo, dataset=CONTINUOUS)["policy_id"])
    assert len(want) == 8 and f"{len(want)} policies" in page.locator("main > p").first.inner_text()
    assert [row[0] for row in _cells(page)] == want
    tab.assert_clean()


def test_the_analyze_page_renders_cleanly(tab):
    page = tab.page
    tab.goto("/analyze")
    headings = page.locator("section h2").all_inner_texts()
    assert re.fullmatch(r"Published \(paper, \d+ scores\)", headings[0]) and headings[1] == "This zoo (3 scores)"
    assert int(re.search(r"\d+", headings[0]).group()) > 100
    paper = _cells(page, "section:nth-of-type(1) table")
    assert {"AntMaze", "MuJoCo"} <= {r[0] for r in paper}
    assert {r[0] for r in _cells(page, "section:nth-of-type(2) table")} == {"Demo"}
    assert "This zoo has no trials on the paper's datasets." in page.locator("main").inner_text()
    tab.screenshot("analyze")
    tab.assert_clean()


def test_the_api_docs_page_renders_cleanly(tab):
    page = tab.page
    tab.goto("/docs")
    ops = page.locator("section.algo h2").all_inner_texts()
    assert {"GET /api/home", "GET /api/search", "GET /api/analyze"} <= set(ops)
    with page.expect_response(lambda r: r.url.endswith("/openapi.json")) as info:
        page.get_by_role("link", name="/openapi.json").click()
    assert info.value.ok and "/api/search" in info.value.json()["paths"]
    tab.goto("/docs")
    tab.screenshot("docs")
    tab.assert_clean()


def test_the_site_has_a_favicon(tab):
    page = tab.page
    with page.expect_response(lambda r: r.url == tab.site("/static/favicon.svg")) as fetched:
        tab.goto("/")  # Chromium fetches the page's icon by itself once the page has loaded
    assert fetched.value.ok and fetched.value.headers["content-type"].startswith("image/svg+xml")
    link = page.locator("head link[rel=icon]")
    assert link.count() == 1 and link.get_attribute("href") == "/static/favicon.svg"
    # /favicon.ico, which browsers ask for whatever a page links, is the same icon: it decodes
    size = page.evaluate("""src => new Promise(done => {
        const img = new Image();
        img.onload = () => done([img.naturalWidth, img.naturalHeight]);
        img.onerror = () => done(null);
        img.src = src;
    })""", "/favicon.ico")
    assert size is not None and min(size) > 0, size
    hop = page.request.get(tab.site("/favicon.ico"), max_redirects=0)
    assert hop.status == 308 and hop.headers["location"] == "/static/favicon.svg", (hop.status, hop.headers)
    for path in ("/favicon.ico", "/static/favicon.svg"):
        r = page.request.get(tab.site(path))
        assert r.ok and r.headers["content-type"].startswith("image/svg+xml"), (path, r.status, r.headers)
        assert r.body().lstrip().startswith(b"<svg"), path
    tab.assert_clean()


_PLAYABLE = "v => v.readyState >= 1 && Number.isFinite(v.duration) && v.duration > 0"


def test_a_researcher_walks_from_home_to_the_strongest_baseline_and_watches_it(tab):
    """home → dataset → its best policy: the jz.load line, and both rollout videos play."""
    page = tab.page
    tab.goto("/")
    row = page.locator("#datasets tbody tr", has=page.get_by_role("link", name=CONTINUOUS, exact=True))
    strongest = row.locator("a.strongest")
    assert strongest.inner_text() == MEDIA_PID  # also one click from home
    href = strongest.get_attribute("href")
    with page.expect_navigation():
        row.get_by_role("link", name=CONTINUOUS, exact=True).click()  # click 1: the dataset
    assert page.url == tab.site(f"/datasets/{CONTINUOUS}")
    first = page.locator("#ranking tbody tr").first
    assert first.locator("td").nth(1).inner_text() == "bc"
    with page.expect_navigation():
        first.get_by_role("link", name=MEDIA_PID, exact=True).first.click()  # click 2: its best policy
    assert page.url == tab.site(f"/policies/{MEDIA_PID}") == tab.site(href)
    assert page.locator("#load").inner_text() == f'import jumpstart_zoo as jz\npolicy = jz.load("{MEDIA_PID}")'
    assert page.locator("#integrity-warning").count() == 0
    videos = page.locator("video")
    assert [v.get_attribute("data-kind") for v in videos.all()] == ["preview", "rollout"]
    durations = []
    for v in videos.all():
        handle = v.element_handle()
        page.wait_for_function(_PLAYABLE, arg=handle, timeout=20_000)
        durations.append(v.evaluate("v => v.duration"))
        assert v.evaluate("v => v.error") is None
    assert all(0 < d < 120 for d in durations), durations
    api = _api(tab, f"/api/policies/{MEDIA_PID}")
    assert [v["url"] for v in api["videos"]] == [v.get_attribute("src") for v in videos.all()]
    videos.first.evaluate("v => { v.currentTime = v.duration / 2; }")  # seeking: byte ranges
    page.wait_for_function("v => !v.seeking && v.currentTime > 0", arg=videos.first.element_handle())
    tab.screenshot("policy-videos")
    tab.assert_clean()
