"""The course pages of `make html` render their math and figures with no network.

One notebook (01_cmdp: display and inline math, figures, a figure in a `solution` cell) runs
at the smoke budget; :func:`safer_lit.notebooks.build_html` renders it, and a real headless
Chromium opens the page and the student page from the file system, offline. Screenshots go
to ``build/smoke/screenshots/`` for a reader to look at.

Chromium is Debian's ``chromium`` package (``.ci/run`` installs it). It is driven over the
DevTools protocol on a pipe (``--remote-debugging-pipe``): no TCP port, no extra package.
"""

import base64
import fcntl
import json
import os
import re
import select
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from safer_lit.notebooks import MATHJAX_CONFIG, build_html, mathjax_dir, run_notebooks
from safer_lit.paths import build_dir

CHROMIUM = "/usr/bin/chromium"
NOTEBOOK = "01_cmdp"
SCREENSHOTS = build_dir("smoke") / "screenshots"
#: the flags the closed network of CI needs: without the background-networking ones
#: Chromium's own update and sync requests are refused and slow the start
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--remote-debugging-pipe"]
#: a hang guard for one DevTools answer (not an assertion on speed)
ANSWER_TIMEOUT = 120.0


class DevTools:
    """A headless Chromium driven over the DevTools protocol on fds 3 and 4.

    Messages are JSON objects, each ended by a NUL byte. Events that arrive while a command
    waits for its answer are kept in :attr:`events`, in order.
    """

    def __init__(self, binary: str, profile: Path, log: Path):
        def high(fd):  # pipe ends above 9, so bash can move them onto 3 and 4
            new = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
            os.close(fd)
            return new

        to_read, self._to = map(high, os.pipe())
        self._from, from_write = map(high, os.pipe())
        self._log = log
        self.proc = subprocess.Popen(
            ["/bin/bash", "-c",
             f'exec "$0" "$@" 3<&{to_read} 4>&{from_write} {to_read}<&- {from_write}>&-',
             binary, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
            pass_fds=(to_read, from_write), stdin=subprocess.DEVNULL,
            stdout=log.open("wb"), stderr=subprocess.STDOUT)
        os.close(to_read)
        os.close(from_write)
        self._buffer = b""
        self._id = 0
        self.events: list[dict] = []

    def _message(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            ready, _, _ = select.select([self._from], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                raise TimeoutError(f"Chromium did not answer in {ANSWER_TIMEOUT} s; its log: "
                                   f"{self._log.read_text(errors='replace')[-2000:]}")
            chunk = os.read(self._from, 1 << 16)
            if not chunk:
                raise RuntimeError(f"Chromium closed the DevTools pipe; its log: "
                                   f"{self._log.read_text(errors='replace')[-2000:]}")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def send(self, method: str, session: str | None = None, **params) -> dict:
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._to, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + ANSWER_TIMEOUT
        while True:
            answer = self._message(deadline)
            if answer.get("id") == self._id:
                if "error" in answer:
                    raise RuntimeError(f"DevTools {method}: {answer['error']}")
                return answer["result"]
            self.events.append(answer)

    def wait_for(self, method: str, session: str) -> dict:
        deadline = time.monotonic() + ANSWER_TIMEOUT
        while True:
            for i, event in enumerate(self.events):
                if event.get("method") == method and event.get("sessionId") == session:
                    return self.events.pop(i)
            self.events.append(self._message(deadline))

    def evaluate(self, session: str, expression: str):
        result = self.send("Runtime.evaluate", session, expression=expression,
                           awaitPromise=True, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"page script failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def close(self) -> None:
        try:
            self.send("Browser.close")
            self.proc.wait(timeout=30)
        except (RuntimeError, TimeoutError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait()
        finally:
            os.close(self._to)
            os.close(self._from)


#: resolves when MathJax's start-up typeset, and the one nbconvert's page queues, are done;
#: false at once when MathJax.js did not load
TYPESET_DONE = """
new Promise(resolve => {
  if (!window.MathJax || !MathJax.Hub) { resolve(false); return; }
  const done = () => MathJax.Hub.Startup.signal.posted.some(m => String(m) === 'End')
                     && !MathJax.Hub.queue.pending && !MathJax.Hub.queue.running;
  const poll = () => done() ? resolve(true) : setTimeout(poll, 100);
  poll();
})
"""
#: what the page shows: TeX sources, their rendered frames, errors, figures
PAGE_REPORT = """
(() => {
  const sources = [...document.querySelectorAll('script[type^="math/tex"]')];
  const markdown = [...document.querySelectorAll('.jp-MarkdownOutput')];
  const html_css = window.MathJax && MathJax.OutputJax && MathJax.OutputJax['HTML-CSS'];
  return {
    mathjax: (window.MathJax && MathJax.version) || null,
    sources: sources.length,
    rendered: sources.filter(s => s.previousElementSibling &&
                                  s.previousElementSibling.matches('.MathJax, .MathJax_Display')).length,
    errors: document.querySelectorAll('.MathJax_Error, .merror, .noError').length,
    font: (html_css && html_css.fontInUse) || null,
    raw_dollars: markdown.filter(m => m.innerText.includes('$')).length,
    images: [...document.images].map(i => [i.complete, i.naturalWidth, i.naturalHeight]),
  };
})()
"""


def open_offline(browser: DevTools, page: Path, shots: str | None) -> dict:
    """Open ``page`` from the file system with the network switched off; report and screenshot."""
    target = browser.send("Target.createTarget", url="about:blank")["targetId"]
    session = browser.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
    try:
        browser.send("Network.enable", session)
        browser.send("Page.enable", session)
        browser.send("Network.emulateNetworkConditions", session, offline=True, latency=0,
                     downloadThroughput=-1, uploadThroughput=-1)
        browser.send("Emulation.setDeviceMetricsOverride", session, width=1200, height=900,
                     deviceScaleFactor=1, mobile=False)
        browser.send("Page.navigate", session, url=page.resolve().as_uri())
        browser.wait_for("Page.loadEventFired", session)
        report = {"typeset": browser.evaluate(session, TYPESET_DONE),
                  **browser.evaluate(session, PAGE_REPORT)}
        report["requests"] = [e["params"]["request"]["url"] for e in browser.events
                              if e.get("method") == "Network.requestWillBeSent"
                              and e.get("sessionId") == session]
        report["screenshots"] = []
        if shots:
            SCREENSHOTS.mkdir(parents=True, exist_ok=True)
            views = {"top": "window.scrollTo(0, 0)",
                     "math": "[...document.querySelectorAll('.MathJax_Display')]"
                             ".at(-1)?.scrollIntoView({block: 'center'})",
                     "figure": "document.images[0]?.scrollIntoView({block: 'center'})"}
            for view, scroll in views.items():
                browser.evaluate(session, scroll)
                png = browser.send("Page.captureScreenshot", session, format="png")["data"]
                path = SCREENSHOTS / f"{shots}-{view}.png"
                path.write_bytes(base64.b64decode(png))
                report["screenshots"].append(path)
        return report
    finally:
        browser.send("Target.closeTarget", targetId=target)


def image_outputs(notebook: Path, skip_tag: str | None = None) -> int:
    """How many PNG figures the notebook's code cells show (leaving out cells tagged ``skip_tag``)."""
    cells = json.loads(notebook.read_text())["cells"]
    return sum("image/png" in output.get("data", {})
               for cell in cells if cell["cell_type"] == "code"
               and skip_tag not in cell["metadata"].get("tags", []) for output in cell["outputs"])


@pytest.fixture(scope="module")
def chromium():
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(f"{CHROMIUM} is missing: the offline-HTML test needs Debian's chromium "
                    f"(apt-get install -y chromium; .ci/run installs it before make test)")
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        browser = DevTools(CHROMIUM, Path(profile), Path(profile).parent / f"{Path(profile).name}.log")
        try:
            yield browser
        finally:
            browser.close()
            (Path(profile).parent / f"{Path(profile).name}.log").unlink(missing_ok=True)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """01_cmdp executed at smoke, rendered by build_html; and the same page with the CDN MathJax."""
    root = tmp_path_factory.mktemp("html")
    results = run_notebooks("smoke", only=[NOTEBOOK], out=root, echo=lambda line: None)
    assert results[0].ok, f"{NOTEBOOK} failed in cell {results[0].cell}: {results[0].error}"
    written = build_html("smoke", source=root, out=root)
    from nbconvert import HTMLExporter

    cdn = build_html("smoke", source=root, out=root / "cdn",
                     mathjax_url=HTMLExporter.mathjax_url.default_value)
    return root, written, cdn


def test_build_html_writes_pages_student_versions_and_mathjax(site):
    root, written, _ = site
    assert written == {"html": [root / "html" / f"{NOTEBOOK}.html"],
                       "html-student": [root / "html-student" / f"{NOTEBOOK}.html"],
                       "student": [root / "student" / f"{NOTEBOOK}.ipynb"]}
    assert (root / "mathjax" / "MathJax.js").read_bytes() == (mathjax_dir() / "MathJax.js").read_bytes()
    for page in written["html"] + written["html-student"]:
        text = page.read_text()
        # the one script a page loads is the local MathJax (no require.js from a CDN); the
        # mermaid loader imports from a CDN only for diagrams, which the notebooks have none of
        assert re.findall(r'<script[^>]*\ssrc="([^"]*)"', text) == \
            [f"../mathjax/MathJax.js?config={MATHJAX_CONFIG}"]
        assert 'class="jp-Mermaid' not in text
    student = json.loads(written["student"][0].read_text())
    tags = [t for c in student["cells"] for t in c["metadata"].get("tags", [])]
    assert "solution" not in tags and "self-check" in tags
    executed = json.loads((root / f"{NOTEBOOK}.ipynb").read_text())
    assert any("solution" in c["metadata"].get("tags", []) for c in executed["cells"])


def test_build_html_rejects_missing_notebooks(tmp_path):
    with pytest.raises(ValueError, match=f"no executed notebooks in {tmp_path}"):
        build_html("smoke", source=tmp_path)
    (tmp_path / "01_cmdp.ipynb").write_text("{}")
    with pytest.raises(ValueError, match=r"\['99_nope'\].*\['01_cmdp'\]"):
        build_html("smoke", source=tmp_path, only=["99_nope"])
    with pytest.raises(ValueError, match="tiny"):
        build_html("tiny", source=tmp_path)


@pytest.mark.parametrize("folder", ["html", "html-student"])
def test_page_renders_math_and_figures_offline(chromium, site, folder):
    root, written, _ = site
    page = written[folder][0]
    report = open_offline(chromium, page, shots=f"{NOTEBOOK}-{folder}")
    # about:blank is MathJax's font-detection face (url('about:blank')), not the network
    not_local = [u for u in report["requests"] if not u.startswith(("file:", "data:", "about:"))]
    assert not not_local, f"the page asked the network for {not_local}"
    assert report["typeset"] and report["mathjax"] == "2.7.9", \
        f"MathJax did not load from ../mathjax: {report}"
    assert report["sources"] > 0 and report["rendered"] == report["sources"], report
    assert report["errors"] == 0 and report["raw_dollars"] == 0, report
    assert report["font"] == "STIX-Web", report
    # the figures: as many as the notebook shows (the student page drops the solution's),
    # each decoded at a real size
    student = folder == "html-student"
    expected = image_outputs(written["student"][0] if student else root / f"{NOTEBOOK}.ipynb")
    assert expected > 0 and len(report["images"]) == expected, report["images"]
    assert all(done and width > 100 and height > 100 for done, width, height in report["images"]), \
        report["images"]
    assert all(path.stat().st_size > 10_000 for path in report["screenshots"])


def test_student_page_drops_the_solution_figures(site):
    root, written, _ = site
    executed = root / f"{NOTEBOOK}.ipynb"
    assert image_outputs(executed, skip_tag="solution") < image_outputs(executed)
    assert image_outputs(written["student"][0]) == image_outputs(executed, skip_tag="solution")


def test_page_that_needs_the_network_does_not_render_here(chromium, site):
    """The control: with nbconvert's default CDN MathJax the same page shows raw TeX offline,
    so the checks above see the local copy at work, not a network that happens to be there."""
    _, _, cdn = site
    report = open_offline(chromium, cdn["html"][0], shots=None)
    assert [u for u in report["requests"] if u.startswith("https://")], report["requests"]
    assert report["typeset"] is False and report["mathjax"] is None, report
    assert report["sources"] == 0 and report["raw_dollars"] > 0, report
