"""Fixtures for driving the site in a real headless browser (Playwright over Debian's Chromium).

A test module loads them as a plugin::

    pytest_plugins = ["browser"]

and defines a module-scoped ``site_zoo`` fixture (the zoo folder to serve); it may also override
the module-scoped ``serve_args`` (extra ``jumpstart-zoo serve`` options; by default
``--workers 0``: no evaluation worker). Then:

* ``browser`` (session): Playwright's Chromium, launched from ``/usr/bin/chromium`` — the Debian
  package that ``scripts/system_packages.sh`` installs. Playwright never downloads a browser
  here; a missing Chromium fails the test with a message naming that script (never a skip).
* ``live_site`` (module): ``jumpstart-zoo serve`` started as a real subprocess on a free port
  over ``site_zoo`` with its own SQLite store and data folder, plus ``serve_args``; a
  :class:`LiveSite` with the base URL, zoo, database and data paths, and the server's log (its
  workers' output too). Stopped, with its workers, at teardown.
* ``tab`` (function): a fresh browser context and page on the live site (a :class:`Tab`) that
  records dialogs, console errors, page errors, failed requests and HTTP errors.

:func:`screenshot` saves a full-page PNG to ``build/screenshots/<name>.png`` under the repo root.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from conftest import stop_process

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOTS = ROOT / "build" / "screenshots"
CHROMIUM = Path("/usr/bin/chromium")
#: Needed on this kind of machine: root (no sandbox), no GPU, a closed network (nothing phoned home).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
EXE = Path(sys.executable).with_name("jumpstart-zoo")
START_TIMEOUT = 90.0  # seconds for the server to answer its first request
VIEWPORT = {"width": 1280, "height": 800}
#: The site's icon (every page links it; Chromium may also ask for /favicon.ico). Chromium fetches
#: it after the page's load and aborts that fetch when the page navigates away first: such an
#: abort is not a failed request of the page's (a missing icon is still an HTTP error).
ICON_PATHS = {"/static/favicon.svg", "/favicon.ico"}

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "LiveSite", "Tab", "browser", "free_port", "live_site",
           "screenshot", "serve", "serve_args", "tab"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LiveSite:
    """A running ``jumpstart-zoo serve``: where it listens and what it serves."""

    url: str  # base URL, no trailing slash
    zoo: Path
    db: Path
    db_url: str
    data: Path
    log: Path
    proc: subprocess.Popen

    def __call__(self, path: str = "/") -> str:
        """The absolute URL of ``path`` on this site."""
        return self.url + path

    def log_tail(self, chars: int = 4000) -> str:
        """The end of the server's stdout and stderr (for failure messages)."""
        return self.log.read_text(errors="replace")[-chars:] if self.log.exists() else ""


@contextlib.contextmanager
def serve(zoo: Path, folder: Path, env: dict[str, str] | None = None,
          args: Sequence[str] = ()) -> Iterator[LiveSite]:
    """Run ``jumpstart-zoo serve`` over ``zoo`` (store, data and log in ``folder``) until the block ends.

    ``args`` are more options of ``serve`` (``--workers 1 --protocol demo``). The server gets a
    copy of this process's environment (``MINARI_DATASETS_PATH`` and the rest) updated with
    ``env``. Waits until ``/`` answers 200; stops (then kills) it afterwards: a stopped server
    stops its workers.
    """
    if not EXE.is_file():
        pytest.fail(f"no console script {EXE}: the project is not installed in this venv")
    folder.mkdir(parents=True, exist_ok=True)
    db = folder / "site.db"
    db_url = f"sqlite:///{db}"
    data = folder / "data"
    port = free_port()
    log = folder / "server.log"
    full_env = {**os.environ, **(env or {})}
    with open(log, "wb") as out:
        proc = subprocess.Popen([str(EXE), "serve", "--zoo", str(zoo), "--db", db_url,
                                 "--data", str(data), "--host", "127.0.0.1", "--port", str(port),
                                 *args],
                                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=full_env, cwd=folder)
    site = LiveSite(f"http://127.0.0.1:{port}", Path(zoo), db, db_url, data, log, proc)
    try:
        _wait_until_up(site)
        yield site
    finally:
        stop_process(proc)


def _wait_until_up(site: LiveSite) -> None:
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        try:
            with urllib.request.urlopen(site("/"), timeout=10) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        if site.proc.poll() is not None:
            pytest.fail(f"jumpstart-zoo serve exited with {site.proc.returncode} before answering:\n"
                        f"{site.log_tail()}")
        if time.monotonic() > deadline:
            pytest.fail(f"jumpstart-zoo serve did not answer {site('/')} within {START_TIMEOUT:.0f} s:\n"
                        f"{site.log_tail()}")
        time.sleep(0.2)


@pytest.fixture(scope="module")
def serve_args() -> list[str]:
    """More ``jumpstart-zoo serve`` options for the module's site: override it in the module.

    No evaluation worker by default (``serve`` starts one otherwise): pages need none.
    """
    return ["--workers", "0"]


@pytest.fixture(scope="module")
def live_site(site_zoo: Path, serve_args: list[str],
              tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveSite]:
    """The site over the module's ``site_zoo``, served by a real ``jumpstart-zoo serve`` process."""
    folder = tmp_path_factory.mktemp("live_site")
    home = folder / "home"
    env = {"JUMPSTART_ZOO_HOME": str(home / "zoo_home"), "HF_HOME": str(home / "hf_home"),
           "HF_HUB_OFFLINE": "1"}
    with serve(site_zoo, folder, env, serve_args) as site:
        yield site


def _launch_failure(exc: BaseException | None = None) -> str:
    why = f"{CHROMIUM} is missing" if exc is None else f"{CHROMIUM} failed to start: {exc}"
    return (f"the browser tests need Debian's Chromium, and {why}. Install it with "
            "`bash scripts/system_packages.sh` (as root; `make test` runs it); Playwright's own "
            "browser download cannot work here, so never run `playwright install`.")


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """Headless Chromium (the Debian package) driven by Playwright, for the whole session."""
    if not (CHROMIUM.is_file() and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(_launch_failure())
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        pytest.fail(f"Playwright for Python is not installed ({exc}); it is pinned in pyproject.toml")
    with sync_playwright() as p:
        try:
            b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        except Exception as exc:  # Playwright's Error: a broken or foreign binary
            pytest.fail(_launch_failure(exc))
        try:
            yield b
        finally:
            b.close()


@dataclass
class Tab:
    """A page on the live site with everything the browser complained about, as it happened."""

    page: Any
    site: LiveSite
    dialogs: list[str] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)
    failed_requests: list[str] = field(default_factory=list)
    http_errors: list[str] = field(default_factory=list)

    def goto(self, path: str, status: int = 200) -> Any:
        """Open ``path`` on the site and check the response's status."""
        response = self.page.goto(self.site(path), wait_until="load")
        assert response is not None and response.status == status, \
            (path, response and response.status, self.site.log_tail())
        return response

    def screenshot(self, name: str) -> Path:
        """Save a full-page screenshot of this page to ``build/screenshots/<name>.png``."""
        return screenshot(self.page, name)

    def problems(self) -> dict[str, list[str]]:
        """Everything recorded so far that a clean page never produces."""
        found = {"dialogs": self.dialogs, "console errors": self.console_errors,
                 "page errors": self.page_errors, "failed requests": self.failed_requests,
                 "HTTP errors": self.http_errors}
        return {k: v for k, v in found.items() if v}

    def assert_clean(self) -> None:
        """No dialog, console error, script error, failed request or HTTP error so far."""
        assert self.problems() == {}, self.problems()


@pytest.fixture
def tab(browser: Any, live_site: LiveSite) -> Iterator[Tab]:
    """A fresh context (no cookies, downloads allowed) and page on the live site."""
    context = browser.new_context(viewport=VIEWPORT, accept_downloads=True, base_url=live_site.url)
    page = context.new_page()
    page.set_default_timeout(15_000)
    t = Tab(page, live_site)

    def on_dialog(dialog: Any) -> None:
        t.dialogs.append(f"{dialog.type}: {dialog.message}")
        dialog.dismiss()

    page.on("dialog", on_dialog)

    def on_console(message: Any) -> None:
        if message.type == "error":
            t.console_errors.append(f"{message.text} ({message.location.get('url', '')})")

    page.on("console", on_console)
    page.on("pageerror", lambda e: t.page_errors.append(str(e)))

    def on_request_failed(request: Any) -> None:
        if not (request.failure == "net::ERR_ABORTED" and urlsplit(request.url).path in ICON_PATHS):
            t.failed_requests.append(f"{request.url}: {request.failure}")

    page.on("requestfailed", on_request_failed)
    page.on("response", lambda r: t.http_errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    try:
        yield t
    finally:
        context.close()


def screenshot(page: Any, name: str) -> Path:
    """Save a full-page screenshot of ``page`` to ``build/screenshots/<name>.png``."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    assert path.stat().st_size > 0
    return path
