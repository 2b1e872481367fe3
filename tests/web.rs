//! The web page in a real headless browser: a real server on loopback, Debian's Chromium driven through
//! selenium by tests/web/page_test.py (load the page, plan the built-in example, see the picture, the scores and
//! the live figures, then the server's field error for a bad request).
//!
//! `.ci/run` installs chromium, chromium-driver and selenium and sets DRAMA_REQUIRE_CHROMIUM=1; elsewhere the
//! test says it was skipped when one of them is missing.

mod common;

use std::{path::Path, time::Duration};

use common::*;

#[tokio::test]
async fn the_page_plans_the_example_and_shows_field_errors_in_chromium() {
    let python = python();
    let chromium = std::env::var("DRAMA_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let driver = std::env::var("DRAMA_CHROMEDRIVER").unwrap_or_else(|_| "/usr/bin/chromedriver".into());
    let needs = [
        (python_imports(&python, "selenium"), "selenium (pip install selenium)"),
        (Path::new(&chromium).exists(), "chromium (apt-get install chromium)"),
        (Path::new(&driver).exists(), "chromedriver (apt-get install chromium-driver)"),
    ];
    if !tools_present("DRAMA_REQUIRE_CHROMIUM", &needs) {
        return;
    }
    let running = start(test_config()).await;
    let shots = Path::new(env!("CARGO_TARGET_TMPDIR")).join("web");
    std::fs::create_dir_all(&shots).unwrap();
    let mut cmd = tokio::process::Command::new(&python);
    cmd.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/web/page_test.py"))
        .arg(format!("http://{}", running.http_addr))
        .arg(&shots)
        .env("DRAMA_CHROMIUM", &chromium)
        .env("DRAMA_CHROMEDRIVER", &driver)
        // selenium's own driver manager must not try to fetch anything
        .env("SE_OFFLINE", "true")
        .kill_on_drop(true);
    // A bound, not a speed assumption: the script's own waits (60 s each) fail long before it.
    let out = tokio::time::timeout(Duration::from_secs(600), cmd.output())
        .await
        .expect("the browser test finishes")
        .expect("python runs");
    assert!(
        out.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{}screenshots in {}", String::from_utf8_lossy(&out.stdout), shots.display());
    running.shutdown();
    running.wait().await.unwrap();
}
