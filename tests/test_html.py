"""The offline HTML report in headless Chromium (Debian's chromium + chromium-driver, installed by
.ci/run): it loads from a file path with networking off, logs no console error, draws a non-blank
canvas, and its controls change what is shown."""
import base64
import io
import shutil
import time

import numpy as np
import pytest

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and DRIVER), reason="Debian's chromium and chromium-driver are not installed")


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
              "--window-size=900,700"):
        opts.add_argument(a)
    opts.binary_location = CHROMIUM
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(DRIVER), options=opts)
    d.execute_cdp_cmd("Network.enable", {})
    d.execute_cdp_cmd("Network.emulateNetworkConditions", {"offline": True, "latency": 0, "downloadThroughput": 0, "uploadThroughput": 0})
    yield d
    d.quit()


def _canvas(d) -> np.ndarray:
    from PIL import Image

    url = d.execute_script("return document.querySelector('canvas').toDataURL('image/png')")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",")[1]))).convert("RGB")).astype(int)


def _open(d, path):
    d.get(path.resolve().as_uri())
    for _ in range(100):
        if d.execute_script("return window.MESHREG_READY === true"):
            return
        time.sleep(0.1)
    raise AssertionError("the report never became ready")


def test_report_loads_offline_draws_and_reacts(anny, browser, tmp_path):
    from meshreg import body, geometry
    from meshreg.report_html import write_html

    v, f = body.rest_vertices(), body.faces()
    rng = np.random.default_rng(0)
    pts, _, _ = geometry.sample_surface(v, f, 40_000, rng)
    corr = np.where(rng.random(len(v)) < 0.5, rng.integers(0, len(pts), len(v)), -1)
    path = tmp_path / "report.html"
    write_html(path, pts * 1000, v * 1000, f, values=rng.random(len(v)) * 30, label="error (mm)", vmax=30, correspondences=corr)
    _open(browser, path)
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
    shown = _canvas(browser)
    background = np.array([0xF4, 0xF4, 0xF4])
    assert (np.abs(shown - background).sum(-1) > 30).mean() > 0.01  # the body covers part of the canvas
    assert len({tuple(p) for p in shown.reshape(-1, 3)[::97]}) > 20  # a heat map, not one flat colour
    browser.find_element("id", "show-mesh").click()  # hide the mesh: only the scan's points remain
    hidden = _canvas(browser)
    assert (np.abs(shown - hidden).sum(-1) > 30).mean() > 0.005
    browser.find_element("id", "show-lines").click()
    assert (np.abs(_canvas(browser) - hidden).sum(-1) > 30).mean() > 0.001
    assert "error (mm)" in browser.find_element("id", "legend").text


def test_cli_register_writes_the_report(anny, browser, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from meshreg.synth import SynthOptions, body_case, write_case

    paths = write_case(body_case(5, SynthOptions(kind="points", n_points=15_000)), tmp_path / "case")
    env = {"PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src"), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-m", "meshreg.cli", "register", paths["scan"], "-o", str(tmp_path / "f.ply"),
                        "--method", "nicp", "--html", str(tmp_path / "f.html"), "-q"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    _open(browser, tmp_path / "f.html")
    assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    r = subprocess.run([sys.executable, "-m", "meshreg.cli", "register", paths["scan"], "-o", str(tmp_path / "g.ply"),
                        "--html", str(tmp_path / "g.txt"), "-q"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and not (tmp_path / "g.ply").exists()
