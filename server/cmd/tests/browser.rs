//! The page of `ts2c web` in a real browser (`client/python/tests/browser`:
//! headless Chromium driven by Playwright for Python) against this build's
//! `ts2c`. They need `TS2C_PYTHON` with `pip install ./client/python[test,browser]`
//! and Debian's `chromium`; `.ci/run` installs both and sets
//! `TS2C_REQUIRE_BROWSER=1`, so CI cannot skip them. Elsewhere they say why they skip.

#[test]
fn the_web_page_passes_its_browser_tests_against_this_server() {
    let Some(python) = std::env::var_os("TS2C_PYTHON") else {
        assert!(
            std::env::var_os("TS2C_REQUIRE_BROWSER").is_none(),
            "TS2C_REQUIRE_BROWSER is set but TS2C_PYTHON is not"
        );
        eprintln!("skipped: set TS2C_PYTHON to a Python with ./client/python[test,browser]");
        return;
    };
    let (passed, text) = ts2c_tests::pytest(
        &python,
        env!("CARGO_BIN_EXE_ts2c"),
        &["-rs", "client/python/tests/browser"],
    );
    assert!(passed, "pytest failed:\n{text}");
    eprintln!("{text}");
}
