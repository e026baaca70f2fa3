//! The Python package's tests (`client/python/tests`, pytest) against this
//! build's `ts2c`: gymnasium's Pendulum-v1 trained through `ts2c.Session`,
//! MuJoCo's Hopper-v5 and Walker2d-v5 with their shipped teachers, a killed
//! and restarted client, bad input, test sessions, the stubs against the
//! schema. They need a Python with the package installed
//! (`pip install ./client/python[test]`), named by `TS2C_PYTHON`; `.ci/run`
//! makes that venv and sets `TS2C_REQUIRE_PYTHON=1`, so CI cannot skip them.

#[test]
fn the_python_package_passes_its_tests_against_this_server() {
    let Some(python) = std::env::var_os("TS2C_PYTHON") else {
        assert!(
            std::env::var_os("TS2C_REQUIRE_PYTHON").is_none(),
            "TS2C_REQUIRE_PYTHON is set but TS2C_PYTHON is not"
        );
        eprintln!(
            "skipped: set TS2C_PYTHON to a Python with `pip install ./client/python[test]` (.ci/run does)"
        );
        return;
    };
    let (passed, text) = ts2c_tests::pytest(
        &python,
        env!("CARGO_BIN_EXE_ts2c"),
        &[
            "client/python/tests",
            // The browser's tests need Chromium: server/cmd/tests/browser.rs runs them.
            "--ignore=client/python/tests/browser",
        ],
    );
    assert!(passed, "pytest failed:\n{text}");
    assert!(
        !text.contains("skipped"),
        "no Python test may skip here:\n{text}"
    );
    eprintln!("{text}");
}
