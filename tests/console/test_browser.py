"""The page in a real headless Chromium against a running loop (selenium + Debian's driver)."""

from __future__ import annotations

import re
import time

from live_console import SECRET


def _wait(driver, script: str, timeout_s: float = 60.0, what: str = ""):
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = driver.execute_script(script)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what or script}; last {value!r}")


def _apply(driver, by, name: str, value: str) -> str:
    box = driver.find_element(by.CSS_SELECTOR, f'#params input[name="{name}"]')
    box.clear()
    box.send_keys(value)
    before = driver.find_element(by.ID, "message").text
    driver.find_element(by.ID, "apply").click()
    return _wait(driver, "const m = document.getElementById('message').textContent;"
                 f"return m && m !== {before!r} ? m : null;", 30, "the change's answer")


def test_page_charts_tune_refuse(live_run, browser):
    from selenium.webdriver.common.by import By

    run = live_run(clock="real", rate_hz=200.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    browser.get(run.url + "/")
    # the chart advances with the loop's own cycles and time
    _wait(browser, "return window.ehss && ehss.lastCycle > 0 && "
          "ehss.charts.position.data[0].length > 10", what="first data on the chart")
    c1, x1 = browser.execute_script(
        "return [ehss.lastCycle, ehss.charts.position.data[0].at(-1)]")
    time.sleep(1.5)
    c2, x2, header = browser.execute_script(
        "return [ehss.lastCycle, ehss.charts.position.data[0].at(-1),"
        " document.getElementById('clock').textContent]")
    assert c2 > c1 + 50  # 200 Hz: ~300 cycles in 1.5 s, allow a loaded machine
    assert x2 > x1
    _, status = run.get("/api/status")
    assert abs(status["cycle"] - c2) < 200 * 5
    shown = int(re.search(r"cycle (\d+)", header).group(1))
    assert abs(shown - c2) < 200 * 5
    # the chart's x is the loop's t_s (= cycle / rate), not arrival time
    assert abs(x2 - c2 / 200.0) < 1.0

    # pause freezes the view while data keeps coming; resume catches up
    browser.find_element(By.ID, "pause").click()
    frozen = browser.execute_script("return ehss.charts.position.data[0].at(-1)")
    time.sleep(0.8)
    still, newest = browser.execute_script(
        "return [ehss.charts.position.data[0].at(-1), ehss.lastT]")
    assert still == frozen and newest > frozen
    browser.find_element(By.ID, "pause").click()
    _wait(browser, f"return ehss.charts.position.data[0].at(-1) > {frozen}", 10, "resume")

    # a gain from the page, applied at the acknowledged cycle
    browser.find_element(By.ID, "token").send_keys(SECRET)
    text = _apply(browser, By, "controller.sta.k1", "4.2")
    m = re.search(r"applied at cycle (\d+)", text)
    assert m, text
    applied = int(m.group(1))
    _wait(browser, "return [...document.querySelectorAll('#params tr')].some(tr => "
          "tr.dataset.name === 'controller.sta.k1' && "
          "tr.querySelector('.live').textContent === '4.2')", 10, "live value 4.2")

    # out of range: refused with its message, nothing applied
    text = _apply(browser, By, "controller.sta.k1", "500")
    assert "refused (400)" in text and "out of range" in text and "<= 100" in text, text

    # a forced capture from the page, saved as a file the page names
    browser.find_element(By.ID, "cap-force").click()
    saved = _wait(browser, "const t = document.getElementById('cap-status').textContent;"
                  "return t.includes('saved:') ? t : null;", 30, "the capture's file")
    assert ".capture-1.ehrec" in saved

    # without the token: refused
    browser.find_element(By.ID, "token").clear()
    text = _apply(browser, By, "controller.sta.k1", "4.3")
    assert "refused (401)" in text and "token" in text, text

    events = [e for e in _events_after(run) if e["kind"] == "param"]
    assert [(e["cycle"], e["name"], e["old"], e["new"]) for e in events] == [
        (applied, "controller.sta.k1", 4.7, 4.2)]
    assert "127.0.0.1" in events[0]["who"]


def _events_after(run):
    run.finish()
    return run.events()
