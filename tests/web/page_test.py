"""Drives the service's web page in a real headless Chromium (Debian's chromium and chromedriver, through
selenium): loads the page, plans the built-in example, checks that the picture, the scores and the live figures
appear, then sends a request with a bad field and checks that the server's field error is shown.

Run by tests/web.rs against a server it started on loopback: python page_test.py URL SCREENSHOT_DIR
Exits 0 on success; any failure raises (non-zero exit, with the reason on stderr).
"""

import json
import os
import sys

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select, WebDriverWait

URL, SHOTS = sys.argv[1], sys.argv[2]
# Bounded waits: the server's own work takes milliseconds; the bound only stops a broken page from hanging.
WAIT_S = float(os.environ.get("DRAMA_WEB_WAIT_S", "60"))


def browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = os.environ.get("DRAMA_CHROMIUM", "/usr/bin/chromium")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1400"):
        opts.add_argument(a)
    # the driver is given, so selenium never looks for one elsewhere
    service = Service(executable_path=os.environ.get("DRAMA_CHROMEDRIVER", "/usr/bin/chromedriver"))
    return webdriver.Chrome(service=service, options=opts)


def main():
    d = browser()
    wait = WebDriverWait(d, WAIT_S)
    try:
        d.get(URL + "/")
        assert d.title == "DRAMA planner", d.title
        # the planners come from /v1/planners
        wait.until(lambda d: len(Select(d.find_element(By.ID, "planner")).options) > 1)
        names = [o.get_attribute("value") for o in Select(d.find_element(By.ID, "planner")).options]
        assert "constant-velocity" in names, names

        d.find_element(By.ID, "example").click()
        wait.until(lambda d: len(d.find_element(By.ID, "body").get_property("value")) > 10000)
        example = json.loads(d.find_element(By.ID, "body").get_property("value"))
        assert "scene" in example

        Select(d.find_element(By.ID, "planner")).select_by_value("constant-velocity")
        d.find_element(By.ID, "plan").click()
        img = wait.until(lambda d: d.find_elements(By.ID, "render") or False)[0]
        wait.until(lambda d: d.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img))
        size = d.execute_script("return [arguments[0].naturalWidth, arguments[0].naturalHeight]", img)
        assert size == [1024, 1024], f"picture with the camera strip: {size}"
        scores = d.find_element(By.ID, "scores").text
        assert "PDMS" in scores and "NC" in scores, scores
        pdms = float(next(l for l in scores.splitlines() if l.startswith("PDMS")).split()[-1])
        assert 0.0 <= pdms <= 1.0, pdms
        timings = d.find_element(By.ID, "timings").text
        assert "total" in timings and "render" in timings, timings
        assert "constant-velocity" in d.find_element(By.ID, "status").text
        assert not d.find_element(By.ID, "error").is_displayed()

        # the live panel reads /metrics every 2 s: the plan shows up in it
        wait.until(lambda d: any(
            l.startswith("plans answered") and int(l.split()[-1]) >= 1
            for l in d.find_element(By.ID, "live").text.splitlines()))
        d.save_screenshot(os.path.join(SHOTS, "planned.png"))

        # a bad field: the server's INVALID_ARGUMENT with the field's path, shown in the page
        bad = dict(example)
        bad["scene"] = dict(example["scene"], ego=dict(example["scene"]["ego"], velocity={"x": 1e39, "y": 0.0}))
        d.execute_script("document.getElementById('body').value = arguments[0]", json.dumps(bad))
        d.find_element(By.ID, "plan").click()
        err = wait.until(lambda d: d.find_element(By.ID, "error").is_displayed() and d.find_element(By.ID, "error"))
        text = err.text
        assert "INVALID_ARGUMENT" in text and "scene.ego.velocity.x" in text, text
        assert "refused (400)" in d.find_element(By.ID, "status").text
        assert not d.find_elements(By.ID, "render"), "the earlier picture is cleared"
        d.save_screenshot(os.path.join(SHOTS, "refused.png"))

        # not JSON at all: the page says so without asking the server
        d.execute_script("document.getElementById('body').value = '{not json'")
        d.find_element(By.ID, "plan").click()
        wait.until(lambda d: "not JSON" in d.find_element(By.ID, "error").text)
        print("web page: planned, drew, scored, showed live figures and the server's field error")
    finally:
        d.quit()


if __name__ == "__main__":
    main()
