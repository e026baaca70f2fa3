"""The page of `ts2c web` in a real browser: headless Chromium (Debian's
`chromium`) driven by Playwright, against `ts2c train --set web=...` on
loopback. A Pendulum run: the live view draws the pendulum with the arbiter's
decision, the dashboard fills as evaluations arrive. A driving run: the road
and the cars are drawn. A run with a token: the page asks for it, and the API
refuses without it. Screenshots land in `TS2C_SCREENSHOTS` when set (the
README's come from `TS2C_SCREENSHOTS=docs/images`).

Skipped, saying why, without Playwright or Chromium, unless
`TS2C_REQUIRE_BROWSER=1` (as `.ci/run` sets once it has installed them)."""

from __future__ import annotations

import json
import os
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from conftest import Server, free_port

SMALL = {"eval_every": 400, "eval_episodes": 1, "final_eval_episodes": 1}


def chromium() -> str:
    """The system Chromium, or a skip (a failure under TS2C_REQUIRE_BROWSER=1)."""
    path = os.environ.get("TS2C_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    required = os.environ.get("TS2C_REQUIRE_BROWSER") == "1"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        if required:
            pytest.fail("TS2C_REQUIRE_BROWSER=1 but Playwright is not installed (pip install ./client/python[browser])")
        pytest.skip("no Playwright: pip install ./client/python[browser]")
    if path is None:
        if required:
            pytest.fail("TS2C_REQUIRE_BROWSER=1 but no chromium on PATH")
        pytest.skip("no Chromium (apt-get install chromium)")
    return path


@pytest.fixture
def browser():
    from playwright.sync_api import sync_playwright

    path = chromium()
    with sync_playwright() as p:
        # Root (as in CI containers) cannot use Chromium's sandbox.
        b = p.chromium.launch(executable_path=path, args=["--no-sandbox"])
        yield b
        b.close()


def shot(page, name: str, tmp_path: Path) -> None:
    folder = Path(os.environ.get("TS2C_SCREENSHOTS", tmp_path))
    folder.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(folder / name), full_page=True)


def web_server(tmp_path: Path, name: str, settings: dict | None = None, config: str | None = None):
    port = free_port()
    extra = {"web": f"127.0.0.1:{port}", **SMALL, **(settings or {})}
    kwargs = {"config": config} if config else {}
    return Server(tmp_path, name, extra, **kwargs), f"http://127.0.0.1:{port}"


def frames(page) -> int:
    return int(page.eval_on_selector("#live", "e => e.dataset.frames || 0"))


def points(page, chart: str) -> int:
    return int(page.eval_on_selector(f"#chart-{chart}", "e => e.dataset.points || 0"))


def colours(page) -> int:
    """Distinct colours (4 bits a channel) on a sample of the live canvas: above a few, the
    road and the cars are drawn, not just the background."""
    return page.evaluate(
        """() => {
            const c = document.querySelector('#live');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            const seen = new Set();
            for (let i = 0; i < d.length; i += 4 * 97) seen.add(d[i] >> 4 << 8 | d[i + 1] >> 4 << 4 | d[i + 2] >> 4);
            return seen.size;
        }"""
    )


def test_the_live_view_and_the_dashboard_of_a_pendulum_run(browser, tmp_path):
    server, url = web_server(tmp_path, "web-pendulum")
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 20", timeout=60_000)
        assert page.inner_text("#status") == "live"
        assert page.eval_on_selector("#live", "e => e.dataset.task") == "pendulum"
        scene = page.evaluate("window.ts2c.lastScene")
        assert scene["task"] == "pendulum" and scene["worker"] == 0 and scene["env"] == 0
        decision = scene["decision"]
        assert decision["branch"] in ("warmup", "student", "value_gap", "uncertainty")
        assert len(decision["student_action"]) == 1 and len(decision["teacher_action"]) == 1
        # Past warmup (2000 steps) with evaluations every 400: every chart has points.
        page.wait_for_function(
            "window.ts2c.dashboard && window.ts2c.dashboard.evals.length >= 3"
            " && window.ts2c.dashboard.learner && window.ts2c.dashboard.learner.updates > 0",
            timeout=120_000,
        )
        page.wait_for_timeout(2500)
        for chart in ("test-reward", "train-cost", "takeover", "alpha", "losses"):
            assert points(page, chart) > 0, chart
        dashboard = page.evaluate("window.ts2c.dashboard")
        assert dashboard["teacher_reward"] is not None, "the teacher's score is on the chart"
        shot(page, "web-pendulum.png", tmp_path)
        # A closed page stops its feed; a new one gets the scenes again.
        page.close()
        again = browser.new_page()
        again.goto(url)
        again.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 5", timeout=30_000)
    finally:
        server.stop()


def test_the_live_view_draws_the_road_and_the_cars_of_a_driving_run(browser, tmp_path):
    small_nets = {"sac.hidden": "[32]", "ensemble.hidden": "[32]", "eval_every": 1_000_000}
    server, url = web_server(tmp_path, "web-driving", small_nets, config="deploy/configs/driving-ts2c.toml")
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 20", timeout=60_000)
        assert page.eval_on_selector("#live", "e => e.dataset.task") == "driving"
        scene = page.evaluate("window.ts2c.lastScene")
        assert {"ego", "bodies", "decision"} <= set(scene)
        assert len(scene["decision"]["teacher_action"]) == 2
        # The road came with the first scene and is drawn: the canvas is not all grass.
        drawn = colours(page)
        assert drawn > 4, f"{drawn} colours drawn"
        shot(page, "web-driving.png", tmp_path)
        # The viewer leaves: the episode so far is kept, and replays with its road.
        page.close()
        again = browser.new_page(viewport={"width": 1280, "height": 800})
        again.goto(url)
        again.wait_for_function("window.ts2c.recordings && window.ts2c.recordings.length > 0", timeout=30_000)
        name = again.evaluate("window.ts2c.recordings[window.ts2c.recordings.length - 1].name")
        again.select_option("#sel-replay", name)
        again.wait_for_function("window.ts2c.replay && window.ts2c.replay.index > 3", timeout=10_000)
        assert again.evaluate("window.ts2c.lastScene.task") == "driving"
        replayed = colours(again)
        assert replayed > 4, f"{replayed} colours drawn in the replay"
    finally:
        server.stop()


def test_a_watched_episode_is_recorded_and_replays_in_the_same_view(browser, tmp_path):
    server, url = web_server(tmp_path, "web-replay")
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        # Pendulum episodes are 200 steps: watched, one ends within seconds and is kept.
        page.wait_for_function("window.ts2c.recordings && window.ts2c.recordings.some(r => r.complete)", timeout=60_000)
        first = next(r for r in page.evaluate("window.ts2c.recordings") if r["complete"])
        assert (first["worker"], first["env"], first["task"]) == (0, 0, "pendulum")
        assert first["scenes"] > 10 and first["last_step"] >= first["first_step"]
        files = sorted((tmp_path / "web-replay" / "recordings").glob("*.jsonl"))
        assert first["name"] in [f.name for f in files], files
        lines = [json.loads(line) for line in (tmp_path / "web-replay" / "recordings" / first["name"]).read_text().splitlines()]
        assert lines[0]["type"] == "recording" and len(lines) == first["scenes"] + 1
        assert all(line["type"] == "scene" and line["episode"] == first["episode"] for line in lines[1:])
        # The API refuses names that are not a recording's, and says which are missing.
        for name, status in (("..%2F..%2Fconfig.toml", 400), ("none.jsonl", 404)):
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(f"{url}/api/recordings/{name}", timeout=10)
            assert refused.value.code == status, name
        # Replayed in the live view's canvas: the live socket closes, the scenes play.
        page.select_option("#sel-replay", first["name"])
        page.wait_for_function("document.querySelector('#live').dataset.source === 'replay'", timeout=10_000)
        page.wait_for_function("window.ts2c.replay && window.ts2c.replay.index > 5", timeout=10_000)
        assert page.inner_text("#status") == "replay"
        replay = page.evaluate("window.ts2c.replay")
        assert replay["name"] == first["name"] and replay["length"] == first["scenes"]
        assert page.evaluate("window.ts2c.lastScene.episode") == first["episode"]
        assert page.is_disabled("#teach"), "no teaching while replaying"
        drawn = frames(page)
        page.wait_for_timeout(500)
        assert frames(page) > drawn, "the replay draws frames"
        shot(page, "web-replay.png", tmp_path)
        # Back to live: the socket comes back and live scenes arrive again.
        page.select_option("#sel-replay", "")
        page.wait_for_function("document.querySelector('#live').dataset.source === 'live'", timeout=10_000)
        page.wait_for_function("window.ts2c.lastScene && window.ts2c.lastScene.episode > %d" % first["episode"], timeout=30_000)
        assert page.evaluate("window.ts2c.replay") is None
    finally:
        server.stop()


def test_an_episode_watched_when_the_run_ends_is_kept(browser, tmp_path):
    # 3100 steps of 200-step episodes: the run ends 100 steps into its sixteenth
    # (episode 15). The run does not wait for the page, which may join a few
    # episodes in (CI once saw it join in episode 5): what is checked is relative to
    # the first episode recorded.
    server, url = web_server(tmp_path, "web-end", {"total_steps": 3100})
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 5", timeout=30_000)
        assert server.proc.wait(timeout=120) == 0, server.output()
        folder = tmp_path / "web-end" / "recordings"
        headers = sorted(
            (json.loads(f.read_text().splitlines()[0]) for f in folder.glob("*.jsonl")), key=lambda h: h["episode"]
        )
        first, last = headers[0], headers[-1]
        assert last["episode"] == 15 and not last["complete"], headers
        assert first["episode"] <= 13, f"the page joined in episode {first['episode']}: too late to see a whole one"
        assert last["scenes"] > 10 and last["first_step"] == 0, last
        # Every episode between the one joined and the last is there, whole.
        between = headers[1:-1]
        assert [h["episode"] for h in between] == list(range(first["episode"] + 1, 15)), headers
        assert all(h["complete"] and h["first_step"] == 0 for h in between), between
    finally:
        server.stop()


def test_a_run_with_a_token_asks_for_it(browser, tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    server, url = web_server(tmp_path, "web-token", {"security.token_file": str(token)})
    try:
        for path in ("api/dashboard", "api/recordings", "api/recordings/x.jsonl"):
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(f"{url}/{path}", timeout=10)
            assert refused.value.code == 401, path
        run = json.load(urllib.request.urlopen(f"{url}/api/run", timeout=10))
        assert run["token_required"] is True
        page = browser.new_page()
        page.goto(url)
        page.wait_for_selector("input[type=password]", timeout=30_000)
        page.fill("input[type=password]", "s3cret")
        page.keyboard.press("Enter")
        page.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 5", timeout=60_000)
        page.wait_for_function("window.ts2c.dashboard && window.ts2c.dashboard.learner", timeout=60_000)
        page.wait_for_function("window.ts2c.recordings && window.ts2c.recordings.length > 0", timeout=60_000)
    finally:
        server.stop()


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def test_a_person_teaches_from_the_page_and_the_arbiter_uses_the_keys(browser, tmp_path):
    # Warmup long enough to teach in: the teacher (the person, here) drives every step.
    server, url = web_server(tmp_path, "web-teach", {"warmup_steps": 100_000, "learning_starts": 100_000})
    try:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 5", timeout=60_000)
        assert page.evaluate("window.ts2c.lastScene.decision.human") is False
        page.click("#teach")
        page.wait_for_function("window.ts2c.teaching === true", timeout=10_000)
        latencies = []
        for _ in range(10):
            for key, torque in (("ArrowLeft", 1.0), ("ArrowRight", -1.0)):
                page.keyboard.down(key)
                page.wait_for_function(
                    f"(() => {{ const d = window.ts2c.lastScene.decision;"
                    f" return d.human && Math.abs(d.teacher_action[0] - ({torque})) < 1e-3; }})()",
                    timeout=10_000,
                )
                # Warmup with a person: the behaviour action is the person's, without noise.
                decision = page.evaluate("window.ts2c.lastScene.decision")
                assert decision["action"] == pytest.approx([torque], abs=1e-6)
                page.keyboard.up(key)
        latencies = page.evaluate("window.ts2c.latencies")
        assert len(latencies) >= 10, latencies
        p50, p99 = percentile(latencies, 0.5), percentile(latencies, 0.99)
        print(f"key press to the arbiter's decision seen in the page: p50 {p50:.1f} ms, p99 {p99:.1f} ms over {len(latencies)}")
        shot(page, "web-teach.png", tmp_path)
        # Closing the page lets go of the teacher slot: the run's own teacher drives again.
        page.close()
        watcher = browser.new_page()
        watcher.goto(url)
        watcher.wait_for_function(
            "window.ts2c.lastScene && window.ts2c.lastScene.decision.human === false", timeout=10_000
        )
    finally:
        server.stop()


def test_a_page_beside_the_roles_teaches_through_the_arbiters_grpc(browser, tmp_path):
    """`ts2c web --arbiter URL` in its own process, beside the learner, the arbiter
    and a worker that meet at a router: the person's keys reach the arbiter over
    its `Teacher.Connect`."""
    import subprocess

    from conftest import ROOT, ts2c_binary

    router = f"tcp/127.0.0.1:{free_port()}"
    grpc, web = free_port(), free_port()
    settings = {
        "name": "web-roles",
        "runs_dir": str(tmp_path),
        "total_steps": 1_000_000,
        "warmup_steps": 100_000,
        "learning_starts": 100_000,
        "eval_every": 1_000_000,
        "grpc": "",
        "sac.hidden": "[32]",
        "ensemble.members": 2,
        "ensemble.hidden": "[32]",
    }
    config = ["--config", str(ROOT / "deploy/configs/pendulum-ts2c.toml")]
    for key, value in settings.items():
        config += ["--set", f"{key}={value}"]
    commands = [
        ["router", "--listen", router],
        ["learner", *config, "--router", router],
        ["arbiter", *config, "--router", router, "--grpc", f"127.0.0.1:{grpc}"],
        ["worker", *config, "--router", router],
        ["web", *config, "--router", router, "--listen", f"127.0.0.1:{web}", "--arbiter", f"http://127.0.0.1:{grpc}"],
    ]
    logs = [open(tmp_path / f"{c[0]}.log", "w+") for c in commands]
    procs = [
        subprocess.Popen([ts2c_binary(), *c], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        for c, log in zip(commands, logs)
    ]
    try:
        page = browser.new_page()
        for _ in range(100):
            try:
                page.goto(f"http://127.0.0.1:{web}/")
                break
            except Exception:
                page.wait_for_timeout(200)
        page.wait_for_function("Number(document.querySelector('#live').dataset.frames || 0) > 5", timeout=60_000)
        page.click("#teach")
        page.wait_for_function("window.ts2c.teaching === true", timeout=15_000)
        page.keyboard.down("ArrowLeft")
        page.wait_for_function(
            "(() => { const d = window.ts2c.lastScene.decision;"
            " return d.human && Math.abs(d.teacher_action[0] - 1) < 1e-3 && Math.abs(d.action[0] - 1) < 1e-6; })()",
            timeout=15_000,
        )
        page.keyboard.up("ArrowLeft")
    except Exception:
        for c, log in zip(commands, logs):
            log.flush()
            log.seek(0)
            print(f"--- ts2c {c[0]}:\n{log.read()[-3000:]}")
        raise
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        for log in logs:
            log.close()


def test_the_persons_takeover_key_overrules_the_rule_after_warmup(browser, tmp_path):
    server, url = web_server(tmp_path, "web-takeover", {"warmup_steps": 300, "learning_starts": 300})
    try:
        page = browser.new_page()
        page.goto(url)
        page.wait_for_function(
            "window.ts2c.lastScene && window.ts2c.lastScene.decision.branch !== 'warmup'", timeout=60_000
        )
        page.click("#teach")
        page.wait_for_function("window.ts2c.teaching === true", timeout=10_000)
        page.keyboard.down("Space")
        page.keyboard.down("ArrowLeft")
        page.wait_for_function(
            "(() => { const d = window.ts2c.lastScene.decision;"
            " return d.branch === 'human' && d.takeover && d.human && Math.abs(d.action[0] - 1) < 1e-6; })()",
            timeout=15_000,
        )
        # Counted apart: the workers' counters carry the person's takeovers.
        page.wait_for_function(
            "window.ts2c.dashboard && Object.values(window.ts2c.dashboard.workers)"
            ".some(w => w.human_takeovers > 0)",
            timeout=30_000,
        )
        # Marked in the transitions: the learner stored them as the person's takeovers.
        page.wait_for_function(
            "window.ts2c.dashboard && window.ts2c.dashboard.learner"
            " && window.ts2c.dashboard.learner.human_takeovers > 0",
            timeout=30_000,
        )
        learner = page.evaluate("window.ts2c.dashboard.learner")
        assert learner["human_actions"] >= learner["human_takeovers"] > 0, learner
        page.keyboard.up("Space")
        # Without the key the rule decides again (the person's action is still the teacher's).
        page.wait_for_function("window.ts2c.lastScene.decision.branch !== 'human'", timeout=15_000)
        page.keyboard.up("ArrowLeft")
    finally:
        server.stop()
