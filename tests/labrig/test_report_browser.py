"""The report in a real browser: headless Chromium (Debian's package) driven through WebDriver.

Checks what a person opening report.html would meet: every image decodes, the
console shows no error, the comparison table and the confidence table are
there with this session's methods. ``.ci/run`` installs ``chromium`` and
``chromium-driver`` when they are absent; without them this test skips and says
why.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
from processkit import extra_methods, make_sweep_session

from labrig import process as P
from labrig.report import build_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
# flags for a sandbox-less, offline machine: no GPU, no QUIC, no first-run or update traffic
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage")

pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="headless Chromium is not installed (Debian: apt-get install -y chromium "
           "chromium-driver; .ci/run does it when it can)")


@pytest.fixture(scope="module")
def report_html(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("browser")
    d = make_sweep_session(root / "sweep", n=24, step_deg=15.0, untracked=(3,))
    with extra_methods():
        P.process_session(d.path, "markers", executor="serial",
                          options={"markers": {"min_markers": 3}}, progress=False)
    return build_report(d.path, root / "report", calibration=d.T_support_cam).html


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="labrig-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _table_after(driver, heading: str) -> list[list[str]]:
    from selenium.webdriver.common.by import By

    table = driver.find_element(
        By.XPATH, f"//h2[normalize-space()='{heading}']/following-sibling::table[1]")
    return [[c.text for c in row.find_elements(By.XPATH, "./th|./td")]
            for row in table.find_elements(By.TAG_NAME, "tr")]


def test_the_report_opens_in_chromium(report_html, browser):
    from selenium.webdriver.common.by import By

    browser.get(report_html.as_uri())
    assert browser.title.startswith("labrig report")
    images = browser.find_elements(By.TAG_NAME, "img")
    assert len(images) == 4  # errors, CDFs, confidence, overlays of the one method
    for img in images:
        w, h = browser.execute_script(
            "return arguments[0].complete ? [arguments[0].naturalWidth, "
            "arguments[0].naturalHeight] : [0, 0];", img)
        assert w > 100 and h > 100, img.get_attribute("alt")
    errors = [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    assert errors == []
    comparison = _table_after(browser, "Comparison with the reference")
    assert len(comparison) >= 4 and any("markers (ours)" in cell for cell in comparison[0])
    assert any("Chiodini" in c or "reference" in c.lower() for c in comparison[0])
    confidence = _table_after(browser, "Confidence without ground truth")
    assert confidence[0][:4] == ["method", "signals", "precision", "recall"]
    assert [row[0] for row in confidence[1:]] == ["markers", "markers"]
