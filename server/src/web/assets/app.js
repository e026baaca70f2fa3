// ts2c web: live viewer and dashboard for one ts2c run.
// Plain browser JavaScript, no libraries: works offline from the embedded assets.
'use strict';

const COLORS = {
  student: '#4ade80', teacher: '#fb923c', grid: '#252c35', axis: '#6b7583',
  text: '#e6e9ee', muted: '#9aa4b2', bad: '#f87171',
};
const BODY_COLORS = { car: '#60a5fa', slow_car: '#a78bfa', broken: '#facc15', cone: '#fb923c' };
const VIEW_METRES = 60;          // metres across the shorter side of the live canvas
const MAX_STEER = Math.PI / 4;   // how far a full steering action turns the action arrow
const DASH_PERIOD_MS = 2000;
const RETRY_MS = 2000;
// Human teacher: keys by KeyboardEvent.code (the physical key, so WASD sits in the
// same place on any keyboard layout).
const TEACH_KEYS = {
  ArrowLeft: 'left', KeyA: 'left', ArrowRight: 'right', KeyD: 'right',
  ArrowUp: 'up', KeyW: 'up', ArrowDown: 'down', KeyS: 'down',
  // Held: the person takes control whatever the rule says (HACO's takeover key).
  Space: 'takeover',
};
const HEARTBEAT_MS = 80;  // the server wants input at least every 100 ms; room for timer jitter
const DEAD_ZONE = 0.1;    // gamepad sticks and triggers never rest at exactly 0
const MATCH_EPS = 1e-3;   // a scene's teacher action "is" the sent input within this
const REPLAY_MS = 100;    // one recorded scene per 0.1 s: a driving step in real time
const RECORDINGS_PERIOD_MS = 5000;
const RECORDINGS_AFTER_EPISODE_MS = 300; // a moment for the server to write the ended episode

// Shared state; also the hook for automated browser tests.
// teaching: as the server last confirmed; latencies: ms from an input change to the
// first scene whose human teacher action shows it; lastInput: the person's input;
// replay: null when live, else { name, index, length, playing }; recordings: the last
// list of recorded episodes (api/recordings' `episodes`).
const ts2c = {
  lastScene: null, frames: 0, dashboard: null,
  teaching: false, latencies: [], lastInput: { steer: 0, throttle: 0 },
  replay: null, recordings: [],
};
window.ts2c = ts2c;

const state = {
  token: sessionStorage.getItem('ts2c-token') || '',
  run: null,
  awaitingToken: false,
  socket: null,
  socketOpen: false,
  everOpened: false,
  retryTimer: null,
  bootTimer: null,
  dashTimer: null,
  dashBusy: false,  // one dashboard request at a time, so polls never double up
  redraw: true,     // redraw the live canvas without counting a frame (e.g. on connect)
  road: null,       // the last road received; drawn until a new one comes
  sceneSeq: 0,      // bumped per scene message; the render loop draws only when it changed
  drawnSeq: -1,
  arrivals: [],     // receive times within the last second, for the fps readout
  liveInfo: '',
  liveEpisode: null, // the episode of the last live scene, to notice one ending
  replay: null,     // the recording on screen (see startReplay), or null when live
  recTimer: null,
  recBusy: false,   // one recordings request at a time
  recAgain: false,  // a refresh asked for while one was in flight: run it after
  recKey: '',       // what the replay select's options were built from
};

const teach = {
  wanted: false,    // the person asked to teach this env; survives a reconnect
  held: new Set(),  // codes of the teaching keys held down
  pad: null,        // the last gamepad reading beyond the dead zone, or null
  input: { steer: 0, throttle: 0 },
  inputT: 0,        // performance.now() at the event that set `input`
  change: null,     // the latest input change { steer, throttle, t, matched }, for latencies
  heartbeat: null,
};

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- helpers

/** A finite number or null: early in a run any field may be missing or null. */
function num(v) {
  return typeof v === 'number' && Number.isFinite(v) ? v : null;
}

const clamp1 = (v) => Math.max(-1, Math.min(1, num(v) || 0));

function fmt(v, digits = 3) {
  const x = num(v);
  if (x === null) return '–';
  if (Number.isInteger(x)) return x.toLocaleString('en-US');
  const a = Math.abs(x);
  if (a >= 1000) return x.toFixed(0);
  return a >= 1 ? x.toFixed(2) : x.toPrecision(digits);
}

/** Tick label: short for big step counts, decimals from the tick spacing. */
function fmtTick(v, step) {
  const a = Math.abs(v);
  if (a >= 1e6 && step >= 1e5) return +(v / 1e6).toFixed(2) + 'M';
  if (a >= 1e4 && step >= 1e3) return +(v / 1e3).toFixed(1) + 'k';
  return v.toFixed(Math.max(0, Math.min(6, -Math.floor(Math.log10(step)))));
}

/** Sizes the canvas backing store to its CSS box at the device pixel ratio. */
function fitCanvas(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, canvas.clientWidth), h = Math.max(1, canvas.clientHeight);
  const bw = Math.round(w * dpr), bh = Math.round(h * dpr);
  if (canvas.width !== bw || canvas.height !== bh) {
    canvas.width = bw;
    canvas.height = bh;
  }
  const ctx = canvas.getContext('2d');
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { ctx, w, h };
}

/** Fills one string; `font` is a size/weight prefix such as '600 13px'. */
function text(ctx, str, x, y, { color = COLORS.text, font = '12px', align = 'left', base = 'top' } = {}) {
  ctx.font = font + ' system-ui, sans-serif';
  ctx.fillStyle = color;
  ctx.textAlign = align;
  ctx.textBaseline = base;
  ctx.fillText(str, x, y);
}

/** Adds a polyline [[x, y], ...] to the current path. */
function tracePath(ctx, pts, moveFirst = true) {
  pts.forEach((p, i) => (i === 0 && moveFirst ? ctx.moveTo(p[0], p[1]) : ctx.lineTo(p[0], p[1])));
}

function strokeLine(ctx, pts, color, width, dash = []) {
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.setLineDash(dash);
  ctx.beginPath();
  tracePath(ctx, pts);
  ctx.stroke();
  ctx.setLineDash([]);
}

function disc(ctx, x, y, r, color) {
  ctx.fillStyle = color;
  ctx.beginPath();
  ctx.arc(x, y, r, 0, 2 * Math.PI);
  ctx.fill();
}

function arrowHead(ctx, x, y, dir, size, color) {
  const p = (a, r) => [x + Math.cos(a) * r, y + Math.sin(a) * r];
  ctx.fillStyle = color;
  ctx.beginPath();
  tracePath(ctx, [p(dir, size * 0.4), p(dir + 2.5, size), p(dir - 2.5, size)]);
  ctx.fill();
}

// ---------------------------------------------------------------- token and fetch

class AuthError extends Error {}

/** Fetches JSON (or, with asText, the text) with the bearer token; a 401 asks the user
 * for a token again. Other failures throw an Error whose `status` is the HTTP status. */
async function api(path, asText = false) {
  const headers = state.token ? { Authorization: 'Bearer ' + state.token } : {};
  const res = await fetch(path, { headers, cache: 'no-store' });
  if (res.status === 401) {
    askToken(state.token ? 'token rejected, try again' : '');
    throw new AuthError('unauthorised');
  }
  if (!res.ok) throw Object.assign(new Error(path + ': HTTP ' + res.status), { status: res.status });
  return asText ? res.text() : res.json();
}

/** Shows the token form and pauses the socket and the polling until it is sent. */
function askToken(message) {
  state.token = '';
  sessionStorage.removeItem('ts2c-token');
  state.awaitingToken = true;
  closeSocket();
  clearTimeout(state.dashTimer);
  clearTimeout(state.recTimer);
  $('token-msg').textContent = message || '';
  $('token-form').hidden = false;
  $('token-input').focus();
  updateStatus();
}

function onTokenSubmit(ev) {
  ev.preventDefault();
  const token = $('token-input').value.trim();
  if (!token) return;
  state.token = token;
  sessionStorage.setItem('ts2c-token', token);
  state.awaitingToken = false;
  $('token-input').value = '';
  $('token-form').hidden = true;
  clearTimeout(state.bootTimer);
  boot();
}

// ---------------------------------------------------------------- run info

/** Loads /api/run, then starts the live socket and the dashboard poll. */
async function boot() {
  try {
    state.run = await api('api/run');
  } catch (err) {
    // Not an auth problem: the server may not be up yet, so keep trying.
    if (!(err instanceof AuthError)) state.bootTimer = setTimeout(boot, RETRY_MS);
    updateStatus();
    return;
  }
  showRun(state.run);
  if (state.run.token_required && !state.token) return askToken('');
  connect();
  pollDashboard();
  pollRecordings();
}

function fillSelect(select, count) {
  const keep = select.value;
  select.innerHTML = '';
  for (let i = 0; i < Math.max(1, count | 0); i++) select.add(new Option(String(i), String(i)));
  if (keep && +keep < select.options.length) select.value = keep;
}

function showRun(run) {
  $('run-name').textContent = run.name || '(unnamed run)';
  $('run-task').textContent = run.task || '?';
  document.title = 'ts2c web · ' + (run.name || '');
  fillSelect($('sel-worker'), run.workers);
  fillSelect($('sel-env'), run.num_envs);
  $('config').textContent = run.config || '(no config)';
  if (!$('live').dataset.task) $('live').dataset.task = run.task || '';
}

// ---------------------------------------------------------------- live socket

function socketUrl() {
  const url = new URL('ws/live', location.href);
  url.protocol = location.protocol === 'https:' ? 'wss:' : 'ws:';
  url.searchParams.set('worker', $('sel-worker').value || '0');
  url.searchParams.set('env', $('sel-env').value || '0');
  if (state.token) url.searchParams.set('token', state.token);
  return url.toString();
}

function closeSocket() {
  clearTimeout(state.retryTimer);
  const s = state.socket;
  state.socket = null;
  state.socketOpen = false;
  // A deliberate close must neither retry nor deliver the old env's last scenes.
  if (s) [s.onclose, s.onmessage] = [null, null];
  if (s) s.close();
  serverTeachingEnded(); // the server's teaching belongs to the socket
}

function connect() {
  closeSocket();
  if (state.awaitingToken || state.replay) return; // a replay needs no socket
  const socket = new WebSocket(socketUrl()); // the URL is built by URL(), so it cannot be malformed
  state.socket = socket;
  socket.onopen = () => {
    state.socketOpen = state.everOpened = state.redraw = true;
    updateStatus();
    if (teach.wanted) sendJson({ type: 'teach', on: true }); // a new socket starts not teaching
  };
  socket.onmessage = (ev) => onMessage(ev.data);
  socket.onclose = () => {
    state.socket = null;
    state.socketOpen = false;
    state.redraw = true;
    serverTeachingEnded();
    updateStatus();
    scheduleRetry();
  };
  socket.onerror = () => {}; // onclose follows and schedules the retry
  updateStatus();
}

function scheduleRetry() {
  clearTimeout(state.retryTimer);
  state.retryTimer = setTimeout(connect, RETRY_MS);
}

/** Switching worker or env: forget the old env's road and scene; a replay ends. */
function onSelectionChange() {
  stopTeaching(''); // on the old socket: the person chose to watch another env
  goLive();
}

/** Forgets the scene and road on screen (another env, or a replay starting or ending). */
function clearScene() {
  state.road = null;
  ts2c.lastScene = null;
  state.sceneSeq++;
  state.arrivals = [];
  state.liveEpisode = null;
}

function onMessage(data) {
  let msg = null;
  try { msg = JSON.parse(data); } catch (err) { return; }
  if (!msg) return;
  if (msg.type === 'error') return showLiveError(String(msg.message || 'error'));
  if (msg.type === 'teaching') return onTeaching(msg);
  if (msg.type !== 'scene') return;
  matchLatency(msg.decision);
  if (msg.road) state.road = msg.road;
  ts2c.lastScene = msg; // only the newest is kept: frames are never queued
  state.sceneSeq++;
  state.arrivals.push(performance.now());
  noticeEpisode(num(msg.episode));
  if ($('live-error').dataset.kind !== 'replay') showLiveError(''); // a failed replay's stays
}

/** A new live episode: the one that ended may now be a recording, so list it soon. */
function noticeEpisode(episode) {
  if (episode === null) return;
  if (state.liveEpisode !== null && episode !== state.liveEpisode) {
    setTimeout(refreshRecordings, RECORDINGS_AFTER_EPISODE_MS);
  }
  state.liveEpisode = episode;
}

/** kind 'replay' marks an error that live scenes do not clear (the person's choice does). */
function showLiveError(message, kind = 'live') {
  $('live-error').textContent = message;
  $('live-error').hidden = !message;
  $('live-error').dataset.kind = kind;
}

/** #status: replay beats finished beats live; connecting only until the first socket opens. */
function updateStatus() {
  const dash = ts2c.dashboard;
  const finished = !!(dash && (dash.finished || (dash.learner && dash.learner.finished)));
  let s = 'disconnected';
  if (state.replay) s = 'replay';
  else if (finished) s = 'finished';
  else if (state.socketOpen) s = 'live';
  else if (!state.everOpened && !state.awaitingToken) s = 'connecting';
  if ($('status').textContent !== s) $('status').textContent = s;
  $('status-dot').className = 'dot ' + s;
}

/** Sends one JSON message if the socket is open; a closed one drops it (onopen re-asks). */
function sendJson(msg) {
  const s = state.socket;
  if (!s || !state.socketOpen || s.readyState !== WebSocket.OPEN) return false;
  s.send(JSON.stringify(msg));
  return true;
}

// ---------------------------------------------------------------- human teacher

function toggleTeach() {
  if (state.replay) return; // the button is disabled then: nothing to teach in a recording
  if (teach.wanted) stopTeaching('');
  else startTeaching();
}

function startTeaching() {
  teach.wanted = true;
  resetInput();
  $('teach-msg').textContent = '';
  sendJson({ type: 'teach', on: true }); // with the socket down, onopen asks instead
  clearInterval(teach.heartbeat);
  teach.heartbeat = setInterval(sendInput, HEARTBEAT_MS);
  updateTeachUi();
}

/** Ends teaching on the page at once; the server's answer, if any, only confirms it.
 * tellServer is false when the server itself ended it. */
function stopTeaching(message, tellServer = true) {
  const was = teach.wanted || ts2c.teaching;
  teach.wanted = false;
  ts2c.teaching = false;
  clearInterval(teach.heartbeat);
  teach.heartbeat = null;
  if (was && tellServer) sendJson({ type: 'teach', on: false });
  resetInput();
  $('teach-msg').textContent = message;
  updateTeachUi();
}

/** The socket closed: the server no longer uses our input, but the wish to teach stays. */
function serverTeachingEnded() {
  if (!ts2c.teaching) return;
  ts2c.teaching = false;
  updateTeachUi();
}

function onTeaching(msg) {
  const on = msg.on === true;
  // A late yes to a request the person already withdrew: say no again (teach off is idempotent).
  if (on && !teach.wanted) return void sendJson({ type: 'teach', on: false });
  // Refused, or ended by the server (idle page, run over): don't ask again on reconnect.
  if (!on && teach.wanted) return stopTeaching(String(msg.message || 'teaching ended'), false);
  ts2c.teaching = on;
  if (on) {
    $('teach-msg').textContent = '';
    sendInput(); // the server holds no input yet: give it the current one now
  }
  updateTeachUi();
}

function resetInput() {
  teach.held.clear();
  teach.pad = null;
  teach.input = { steer: 0, throttle: 0 };
  teach.inputT = performance.now();
  teach.change = null;
  ts2c.lastInput = { steer: 0, throttle: 0 };
}

/** Sends the current input; called on every change and as the heartbeat. Only once the
 * server has agreed, so a refusing server never gets input. */
function sendInput() {
  if (!teach.wanted || !ts2c.teaching) return;
  const { steer, throttle, takeover } = teach.input;
  // t stays the time of the event that set this value, also in heartbeats.
  sendJson({ type: 'input', steer, throttle, takeover: !!takeover, t: teach.inputT });
}

/** Recomputes the input from the pad and the keys; sends and records it if it changed. */
function updateInput(t) {
  const next = teach.pad || keyInput(); // a pad beyond its dead zone wins over the keys
  const cur = teach.input;
  if (next.steer === cur.steer && next.throttle === cur.throttle && !!next.takeover === !!cur.takeover) return;
  teach.input = next;
  teach.inputT = t;
  teach.change = { ...next, t, matched: false };
  ts2c.lastInput = { ...next };
  sendInput(); // at once: the heartbeat only keeps the server from calling the page idle
  updateTeachBars();
}

function keyInput() {
  const held = (dir) => [...teach.held].some((code) => TEACH_KEYS[code] === dir);
  // Positive steer = left, as the scenes steer. The pendulum takes the same value as its
  // torque, positive = counter-clockwise, so left arrow / A = +1 there too.
  const steer = held('left') ? 1 : held('right') ? -1 : 0;
  const throttle = held('up') ? 1 : held('down') ? -1 : 0;
  return { steer, throttle, takeover: held('takeover') };
}

function isTextField(el) {
  return !!el && (el.tagName === 'INPUT' || el.tagName === 'TEXTAREA' || el.isContentEditable);
}

function onKey(ev) {
  if (!teach.wanted || !TEACH_KEYS[ev.code] || isTextField(ev.target)) return;
  const down = ev.type === 'keydown';
  if (down && (ev.ctrlKey || ev.metaKey || ev.altKey)) return; // leave browser shortcuts alone
  ev.preventDefault(); // no page scrolling, and no focused <select> changing env under the driver
  if (down) teach.held.add(ev.code);
  else teach.held.delete(ev.code);
  updateInput(performance.now());
}

/** Keys released while the window had no focus never send keyup: forget them all. */
function onBlur() {
  if (!teach.held.size) return;
  teach.held.clear();
  updateInput(performance.now());
}

function onVisibilityChange() {
  if (document.hidden && teach.wanted) stopTeaching('teaching stopped: the page was hidden');
  if (!document.hidden) refreshRecordings(); // the poll skipped the hidden time
}

const deadZone = (v) => (Math.abs(num(v) || 0) > DEAD_ZONE ? num(v) : 0);
// 0.01 steps: an analogue stick jitters, and each change would be a message.
const round2 = (v) => Math.round(v * 100) / 100;

/** The first pad whose left stick x or triggers are beyond the dead zone, or null. */
function readGamepad() {
  let pads = [];
  try {
    pads = navigator.getGamepads ? navigator.getGamepads() : [];
  } catch (err) {
    return null; // e.g. refused outside a secure context
  }
  for (const p of pads || []) {
    if (!p || !p.connected) continue;
    const button = (i) => (p.buttons[i] ? p.buttons[i].value : 0);
    const x = deadZone(p.axes[0]), throttle = deadZone(button(7)), brake = deadZone(button(6));
    if (!x && !throttle && !brake && !(p.buttons[0] && p.buttons[0].pressed)) continue;
    // Stick right is +x, but positive steer is left.
    // Button 0 (A / cross) held: the takeover key.
    const takeover = !!(p.buttons[0] && p.buttons[0].pressed);
    return { steer: round2(clamp1(-x)), throttle: round2(clamp1(throttle - brake)), takeover };
  }
  return null;
}

/** Per animation frame: the Gamepad API has no events for stick moves, only polling. */
function pollTeacherInput() {
  if (!teach.wanted) return;
  teach.pad = readGamepad();
  updateInput(performance.now());
}

/** Latency from an input change to the first scene that shows it as the human teacher action. */
function matchLatency(d) {
  const c = teach.change;
  if (!c || c.matched || !d || d.human !== true || !Array.isArray(d.teacher_action)) return;
  const sent = [c.steer, c.throttle];
  const n = Math.min(d.teacher_action.length, sent.length); // act_dim: 1 for the pendulum
  if (n === 0) return;
  for (let i = 0; i < n; i++) {
    const a = num(d.teacher_action[i]);
    if (a === null || Math.abs(a - sent[i]) > MATCH_EPS) return;
  }
  c.matched = true;
  ts2c.latencies.push(performance.now() - c.t);
}

function updateTeachUi() {
  const on = ts2c.teaching;
  const button = $('teach');
  button.textContent = on ? 'Stop teaching' : teach.wanted ? 'Teach: waiting for server…' : 'Teach';
  button.setAttribute('aria-pressed', String(teach.wanted));
  button.disabled = !!state.replay;
  button.title = state.replay ? 'not while replaying: choose live to teach' : '';
  $('teacher-badge').hidden = !on;
  $('teach-bars').hidden = !teach.wanted;
  $('live').dataset.teaching = String(on);
  updateTeachBars();
}

function updateTeachBars() {
  const task = (ts2c.lastScene && ts2c.lastScene.task) || (state.run && state.run.task) || '';
  $('label-steer').textContent = task === 'pendulum' ? 'torque' : 'steer';
  setBar($('bar-steer'), teach.input.steer, true);
  setBar($('bar-throttle'), teach.input.throttle, false);
}

/** A bar filled from its centre; positive steer (left) is drawn leftwards. */
function setBar(el, v, leftIsPositive) {
  const x = leftIsPositive ? -v : v;
  el.style.left = 50 + Math.min(0, x) * 50 + '%';
  el.style.width = Math.abs(x) * 50 + '%';
  el.classList.toggle('neg', v < 0);
  el.dataset.value = String(v);
}

// ---------------------------------------------------------------- live view

function renderLoop() {
  const canvas = $('live');
  const scene = ts2c.lastScene;
  const dpr = window.devicePixelRatio || 1;
  const resized = canvas.width !== Math.round(Math.max(1, canvas.clientWidth) * dpr);
  tickReplay();
  const isNew = state.sceneSeq !== state.drawnSeq;
  if (isNew || resized || state.redraw) {
    state.drawnSeq = state.sceneSeq;
    state.redraw = false;
    drawLive(canvas, scene);
    if (scene && isNew) canvas.dataset.frames = String(++ts2c.frames);
  }
  updateLiveInfo(scene);
  pollTeacherInput();
  requestAnimationFrame(renderLoop);
}

function updateLiveInfo(scene) {
  const now = performance.now();
  while (state.arrivals.length && now - state.arrivals[0] > 1000) state.arrivals.shift();
  const s = scene || {};
  const rate = state.replay ? 'replay' : `${state.arrivals.length} fps received`;
  const line = `step ${fmt(s.step)} · episode ${fmt(s.episode)} · ${rate}`;
  if (line !== state.liveInfo) $('live-info').textContent = state.liveInfo = line;
}

function drawLive(canvas, scene) {
  const { ctx, w, h } = fitCanvas(canvas);
  ctx.fillStyle = '#0b0d10';
  ctx.fillRect(0, 0, w, h);
  const centre = { color: COLORS.muted, font: '14px', align: 'center', base: 'middle' };
  if (!scene) {
    const wait = state.replay ? 'loading the recording' : state.socketOpen ? 'waiting for data' : 'waiting for connection';
    text(ctx, wait, w / 2, h / 2, centre);
    return;
  }
  canvas.dataset.task = scene.task || '';
  if (scene.task === 'pendulum') drawPendulum(ctx, w, h, scene);
  else if (scene.task === 'driving') drawDriving(ctx, w, h, scene);
  else text(ctx, 'no view for task ' + scene.task, w / 2, h / 2, centre);
  drawOverlay(ctx, scene.decision);
  drawActionLegend(ctx, h, scene.task);
}

// Camera: north-up (world +y points up on screen), centred on the ego car, so the
// road stays still while the car turns. Inside, the transform works in metres.
function drawDriving(ctx, w, h, scene) {
  const ego = scene.ego || {};
  const ex = num(ego.x) || 0, ey = num(ego.y) || 0;
  const dpr = window.devicePixelRatio || 1;
  const s = Math.min(w, h) / VIEW_METRES;
  ctx.fillStyle = '#2d5232'; // grass
  ctx.fillRect(0, 0, w, h);

  ctx.save();
  ctx.setTransform(s * dpr, 0, 0, -s * dpr, (w / 2 - ex * s) * dpr, (h / 2 + ey * s) * dpr);
  drawRoad(ctx, state.road);
  for (const b of scene.bodies || []) drawBody(ctx, b, BODY_COLORS[b.kind] || '#cbd5e1', false);
  drawBody(ctx, ego, ego.crashed ? COLORS.bad : '#f8fafc', true);
  const d = scene.decision || {};
  drawSteerArrow(ctx, ego, d.teacher_action, COLORS.teacher);
  drawSteerArrow(ctx, ego, d.student_action, COLORS.student);
  ctx.restore();

  // Readouts go top right: the overlay holds the top left, the legend the bottom.
  const right = { font: '13px', align: 'right' };
  text(ctx, `speed ${fmt(ego.speed)} m/s`, w - 10, 12, right);
  if (ego.crashed) text(ctx, 'CRASHED', w - 10, 30, { ...right, color: COLORS.bad, font: 'bold 16px' });
  if (!state.road) text(ctx, 'no road yet: it comes with the next episode', w / 2, h - 40,
    { color: COLORS.text, align: 'center', base: 'bottom' });
}

function drawRoad(ctx, road) {
  if (!road) return;
  const left = road.left || [], right = road.right || [];
  if (left.length > 1 && right.length > 1) {
    // The surface: along the left edge, then back along the right one.
    ctx.beginPath();
    tracePath(ctx, left);
    tracePath(ctx, right.slice().reverse(), false);
    ctx.fillStyle = '#44474d';
    ctx.fill();
  }
  const dest = road.destination || [];
  if (dest.length > 2) {
    ctx.beginPath();
    tracePath(ctx, dest);
    ctx.closePath();
    ctx.fillStyle = 'rgba(74, 222, 128, 0.30)';
    ctx.fill();
    strokeLine(ctx, dest.concat([dest[0]]), '#4ade80', 0.3);
  }
  strokeLine(ctx, left, '#e5e7eb', 0.25);
  strokeLine(ctx, right, '#e5e7eb', 0.25);
  for (const line of road.lane_lines || []) strokeLine(ctx, line, '#e5e7eb', 0.15, [3, 3]);
}

/** A body as a rectangle rotated to its heading, with a darker nose to show the front. */
function drawBody(ctx, b, color, isEgo) {
  const x = num(b.x), y = num(b.y);
  if (x === null || y === null) return;
  const hl = num(b.half_length) || 2.2, hw = num(b.half_width) || 1;
  ctx.save();
  ctx.translate(x, y);
  ctx.rotate(num(b.heading) || 0);
  ctx.fillStyle = color;
  ctx.fillRect(-hl, -hw, 2 * hl, 2 * hw);
  if (b.kind !== 'cone') {
    ctx.fillStyle = 'rgba(0, 0, 0, 0.35)';
    ctx.fillRect(hl * 0.45, -hw, hl * 0.55, 2 * hw);
  }
  if (isEgo) {
    ctx.strokeStyle = '#38bdf8';
    ctx.lineWidth = 0.35;
    ctx.strokeRect(-hl - 0.3, -hw - 0.3, 2 * hl + 0.6, 2 * hw + 0.6);
  }
  ctx.restore();
}

/** An action as an arrow from the ego car: direction from steering (positive =
 * left = counter-clockwise), length from |throttle|; braking is drawn dashed. */
function drawSteerArrow(ctx, ego, action, color) {
  if (!Array.isArray(action) || action.length < 2) return;
  const steer = clamp1(action[0]), throttle = clamp1(action[1]);
  const x0 = num(ego.x) || 0, y0 = num(ego.y) || 0;
  const dir = (num(ego.heading) || 0) + steer * MAX_STEER;
  const len = 2 + 8 * Math.abs(throttle);
  const x1 = x0 + Math.cos(dir) * len, y1 = y0 + Math.sin(dir) * len;
  strokeLine(ctx, [[x0, y0], [x1, y1]], color, 0.4, throttle < 0 ? [0.8, 0.6] : []);
  arrowHead(ctx, x1, y1, dir, 1.4, color);
}

// angle 0 = upright, positive counter-clockwise on screen; each torque is an arc
// from the top, counter-clockwise for positive torque (the same sign as angle).
function drawPendulum(ctx, w, h, scene) {
  // Low and a little right of centre, so the bob stays clear of the overlay box.
  const L = Math.min(w, h) * 0.3;
  const cx = Math.max(w / 2, Math.min(w - L - 10, 280 + L * 0.5)), cy = h * 0.6;
  const a = num(scene.angle) || 0;
  strokeLine(ctx, [[cx, cy], [cx, cy - L * 1.15]], '#3a4350', 1, [4, 4]); // upright target
  const d = scene.decision || {};
  torqueArc(ctx, cx, cy, L * 0.32, d.student_action, COLORS.student);
  torqueArc(ctx, cx, cy, L * 0.46, d.teacher_action, COLORS.teacher);
  const tx = cx - L * Math.sin(a), ty = cy - L * Math.cos(a);
  ctx.lineCap = 'round';
  strokeLine(ctx, [[cx, cy], [tx, ty]], '#cbd5e1', 8);
  ctx.lineCap = 'butt';
  disc(ctx, tx, ty, 13, '#60a5fa');
  disc(ctx, cx, cy, 6, '#f8fafc');
  const deg = ((a * 180) / Math.PI).toFixed(1);
  text(ctx, `θ ${deg}°  ω ${fmt(scene.angular_velocity)} rad/s`, w - 10, 12, { font: '13px', align: 'right' });
}

function torqueArc(ctx, cx, cy, r, action, color) {
  const u = Array.isArray(action) ? num(action[0]) : null;
  if (u === null) return;
  const torque = clamp1(u);
  const start = -Math.PI / 2;                  // canvas angle of "up"
  const end = start - torque * Math.PI * 0.75; // canvas angles grow clockwise
  ctx.strokeStyle = color;
  ctx.lineWidth = 4;
  ctx.beginPath();
  ctx.arc(cx, cy, r, start, end, torque > 0);
  ctx.stroke();
  if (Math.abs(torque) < 0.02) return;
  const sign = torque > 0 ? -1 : 1; // direction of travel in canvas angle
  const dir = Math.atan2(Math.cos(end) * sign, -Math.sin(end) * sign);
  arrowHead(ctx, cx + r * Math.cos(end), cy + r * Math.sin(end), dir, 10, color);
}

/** Who drives, the branch, the two TS2C rule values against their thresholds, the actions. */
function drawOverlay(ctx, d) {
  const x = 10, y = 10;
  ctx.fillStyle = 'rgba(10, 12, 16, 0.78)';
  ctx.fillRect(x, y, 260, 104);
  if (!d) return text(ctx, 'no decision', x + 10, y + 10, { color: COLORS.muted, font: '13px' });
  const who = d.takeover ? 'TEACHER' : 'STUDENT';
  text(ctx, who, x + 10, y + 8, { color: d.takeover ? COLORS.teacher : COLORS.student, font: 'bold 16px' });
  const after = x + 20 + ctx.measureText(who).width;
  text(ctx, 'branch: ' + (d.branch || '?'), after, y + 10, { color: COLORS.muted, font: '13px' });
  ruleBar(ctx, x + 10, y + 34, 'gap', d.gap, d.eps1, 'eps1');
  ruleBar(ctx, x + 10, y + 54, 'var', d.variance, d.eps2, 'eps2');
  text(ctx, 'student ' + fmtAction(d.student_action), x + 10, y + 72, { color: COLORS.student });
  const teacher = d.human ? (state.replay ? 'teacher (human) ' : 'teacher (you) ') : 'teacher ';
  text(ctx, teacher + fmtAction(d.teacher_action), x + 10, y + 87, { color: COLORS.teacher });
}

function fmtAction(a) {
  if (!Array.isArray(a)) return '–';
  return '[' + a.map((v) => (num(v) === null ? '–' : v.toFixed(2))).join(', ') + ']';
}

/** A bar of value against its threshold (white tick); with no threshold, the value only. */
function ruleBar(ctx, x, y, label, value, eps, epsName) {
  const v = num(value), e = num(eps);
  text(ctx, label, x, y, { color: COLORS.muted });
  const bx = x + 30, bw = 110, bh = 9;
  if (e === null) return text(ctx, `${fmt(v)}  (no ${epsName})`, bx, y);
  const max = Math.max(e * 2, (v || 0) * 1.05, 1e-9);
  ctx.fillStyle = '#2a313b';
  ctx.fillRect(bx, y + 2, bw, bh);
  if (v !== null && v > 0) {
    ctx.fillStyle = v > e ? COLORS.bad : '#94a3b8';
    ctx.fillRect(bx, y + 2, Math.min(1, v / max) * bw, bh);
  }
  ctx.fillStyle = '#f8fafc';
  ctx.fillRect(bx + Math.max(0, Math.min(1, e / max)) * bw - 1, y - 1, 2, bh + 6);
  text(ctx, `${fmt(v)} / ${fmt(e)}`, bx + bw + 8, y);
}

function drawActionLegend(ctx, h, task) {
  const y = h - 16;
  ctx.fillStyle = 'rgba(10, 12, 16, 0.7)';
  ctx.fillRect(4, y - 11, task === 'pendulum' ? 320 : 350, 22);
  let x = 10;
  for (const [name, color] of [['student action', COLORS.student], ['teacher action', COLORS.teacher]]) {
    ctx.fillStyle = color;
    ctx.fillRect(x, y - 2, 16, 4);
    text(ctx, name, x + 20, y, { base: 'middle' });
    x += 30 + ctx.measureText(name).width;
  }
  text(ctx, task === 'pendulum' ? 'arc = torque' : 'dashed = braking', x, y, { color: COLORS.muted, base: 'middle' });
}

// ---------------------------------------------------------------- recordings and replay

/** Polls api/recordings every few seconds while the page is visible. */
function pollRecordings() {
  clearTimeout(state.recTimer);
  if (!document.hidden) refreshRecordings();
  // After a 401, polling resumes once a new token is entered.
  if (!state.awaitingToken) state.recTimer = setTimeout(pollRecordings, RECORDINGS_PERIOD_MS);
}

/** Fetches the list of recordings once and shows it in the replay select. */
async function refreshRecordings() {
  if (state.awaitingToken || !state.run) return;
  if (state.recBusy) return void (state.recAgain = true);
  state.recBusy = true;
  try {
    const list = (await api('api/recordings')) || {};
    ts2c.recordings = Array.isArray(list.episodes) ? list.episodes : [];
    showRecordings(list);
  } catch (err) {
    if (!(err instanceof AuthError)) showRecordingsNote('recordings unavailable: ' + err.message);
  }
  state.recBusy = false;
  if (state.recAgain && !state.awaitingToken) {
    state.recAgain = false;
    refreshRecordings();
  }
}

/** Options for the recordings, newest first, after "live". Rebuilt only when the list
 * changed, so an open dropdown does not flicker; the one replaying stays selectable. */
function showRecordings(list) {
  const select = $('sel-replay');
  const r = state.replay;
  const rows = ts2c.recordings.filter((h) => h && typeof h.name === 'string')
    .map((h) => [h.name, recordingLabel(h), recordingTitle(h)]);
  if (r && !rows.some((row) => row[0] === r.name)) {
    rows.push([r.name, r.header ? recordingLabel(r.header) : r.name, r.name]); // deleted meanwhile
  }
  const key = JSON.stringify(rows);
  if (key !== state.recKey) {
    state.recKey = key;
    select.length = 1; // keeps the "live" option
    for (const [name, label, title] of rows) {
      const option = new Option(label, name);
      option.title = title;
      select.add(option);
    }
  }
  const want = r ? r.name : '';
  if (select.value !== want) select.value = want;
  const off = list.recording === false;
  const why = off ? 'recording is off' + (list.why ? ': ' + list.why : '') : '';
  showRecordingsNote(why);
  select.title = why || 'replay a recorded episode' + (list.dir ? ' (from ' + list.dir + ')' : '');
}

/** "w0 e0 · episode 3 · 187 scenes · 12 takeovers", marked when the episode is partial. */
function recordingLabel(h) {
  const human = num(h.human) ? ` (${fmt(h.human)} human)` : '';
  const partial = h.complete === false ? ' · partial' : '';
  return `w${fmt(h.worker)} e${fmt(h.env)} · episode ${fmt(h.episode)} · ${fmt(h.scenes)} scenes` +
    ` · ${fmt(h.takeovers)} takeovers${human}${partial}`;
}

function recordingTitle(h) {
  const started = num(h.started_ms) === null ? '' : ', started ' + new Date(h.started_ms).toLocaleString();
  const flags = (h.complete === false ? ', not complete' : '') + (h.cut ? ', cut' : '');
  return `${h.name}: steps ${fmt(h.first_step)}–${fmt(h.last_step)}${started}${flags}`;
}

function showRecordingsNote(message) {
  $('replay-note').textContent = message;
  $('replay-note').hidden = !message;
}

/** The replay select: a recording's name, or "" for the live view. */
function onReplaySelect() {
  const name = $('sel-replay').value;
  if (name) startReplay(name);
  else goLive();
}

/** Leaves the live view (teaching, socket) and loads a recording to play from its start. */
async function startReplay(name) {
  stopTeaching(''); // on the socket, before it closes
  closeSocket();    // deliberate: no retry
  clearScene();
  showLiveError('');
  // scenes[i] with roads[i], the last road at or before it; the replay plays from
  // startIndex at startT; scrub: the slider is held.
  const r = {
    name, header: null, scenes: [], roads: [], index: 0, playing: false, loading: true,
    startIndex: 0, startT: 0, scrub: false,
  };
  state.replay = r;
  showReplayMode();
  let body = '';
  try {
    body = await api('api/recordings/' + encodeURIComponent(name), true);
  } catch (err) {
    if (state.replay !== r) return; // the person chose something else meanwhile
    if (err instanceof AuthError) return goLive(); // the token form is up; live waits for it
    return replayFailed(err.status === 404 ? `recording ${name} not found (HTTP 404)` : 'replay failed: ' + err.message);
  }
  if (state.replay !== r) return;
  parseRecording(r, body);
  if (!r.header) r.header = ts2c.recordings.find((h) => h && h.name === name) || null;
  if (!r.scenes.length) return replayFailed(`recording ${name} has no scenes`);
  r.loading = false;
  seekReplay(0);
  setReplayPlaying(true);
}

/** NDJSON: the header line first, then one scene per line; lines that do not parse are skipped. */
function parseRecording(r, body) {
  let road = null;
  for (const line of String(body).split('\n')) {
    if (!line.trim()) continue;
    let msg = null;
    try { msg = JSON.parse(line); } catch (err) { continue; }
    if (!msg || typeof msg !== 'object') continue;
    if (msg.type === 'recording' && !r.header && !r.scenes.length) r.header = msg;
    if (msg.type !== 'scene') continue;
    if (msg.road) road = msg.road; // as onMessage: a scene without one keeps the last
    r.scenes.push(msg);
    r.roads.push(road);
  }
}

function replayFailed(message) {
  goLive();
  showLiveError(message, 'replay');
}

/** Back to the live view: drops the replay, forgets its scene and road, reconnects. */
function goLive() {
  stopReplay();
  $('sel-replay').value = '';
  clearScene();
  showLiveError('');
  connect();
}

function stopReplay() {
  if (!state.replay) return;
  state.replay = null;
  showReplayMode();
}

/** Entering or leaving a replay: the controls, the Teach button, #status, the hooks. */
function showReplayMode() {
  $('replay-box').hidden = !state.replay;
  $('live').dataset.source = state.replay ? 'replay' : 'live';
  state.redraw = true;
  updateReplayUi();
  updateTeachUi();
  updateStatus();
}

/** Shows scene i (clamped) with the road it had; a playing replay goes on from there. */
function seekReplay(i) {
  const r = state.replay;
  if (!r || !r.scenes.length) return;
  r.index = Math.max(0, Math.min(r.scenes.length - 1, Math.round(num(i) || 0)));
  r.startIndex = r.index;
  r.startT = performance.now();
  showReplayScene(r);
}

function showReplayScene(r) {
  state.road = r.roads[r.index];
  ts2c.lastScene = r.scenes[r.index];
  state.sceneSeq++; // the render loop draws it and counts the frame
  updateReplayUi();
}

/** Play from where it is, or from the start once at the end; or pause. */
function setReplayPlaying(on) {
  const r = state.replay;
  if (!r || r.loading) return;
  if (on && r.index >= r.scenes.length - 1 && r.scenes.length > 1) seekReplay(0);
  r.playing = on;
  r.startIndex = r.index;
  r.startT = performance.now();
  updateReplayUi();
}

/** Per animation frame: advances the replay in real time, REPLAY_MS a scene; it pauses at
 * the last one. Computed from the start time, so a slow frame skips scenes, not time. */
function tickReplay() {
  const r = state.replay;
  if (!r || !r.playing || r.scrub) return;
  const last = r.scenes.length - 1;
  const i = Math.min(last, r.startIndex + Math.floor((performance.now() - r.startT) / REPLAY_MS));
  if (i !== r.index) {
    r.index = i;
    showReplayScene(r);
  }
  if (i >= last) setReplayPlaying(false);
}

function onReplaySeek() {
  seekReplay(+$('replay-pos').value);
}

function onScrubStart() {
  if (state.replay) state.replay.scrub = true;
}

/** The slider let go: playing (if it was) goes on from the new position. */
function onScrubEnd() {
  const r = state.replay;
  if (!r || !r.scrub) return;
  r.scrub = false;
  seekReplay(r.index);
}

/** The replay controls and window.ts2c.replay, from state.replay. */
function updateReplayUi() {
  const r = state.replay;
  ts2c.replay = r ? { name: r.name, index: r.index, length: r.scenes.length, playing: r.playing } : null;
  if (!r) return;
  const pos = $('replay-pos');
  pos.max = String(Math.max(0, r.scenes.length - 1)); // before the value, which max clamps
  if (+pos.value !== r.index) pos.value = String(r.index);
  pos.disabled = r.loading;
  const play = $('replay-play');
  play.textContent = r.playing ? 'Pause' : 'Play';
  play.setAttribute('aria-pressed', String(r.playing));
  play.disabled = r.loading;
  const s = r.scenes[r.index] || {};
  $('replay-info').textContent = r.loading ? `loading ${r.name}…`
    : `step ${fmt(s.step)} of episode ${fmt(s.episode)} · ${r.index + 1}/${r.scenes.length}`;
}

// ---------------------------------------------------------------- dashboard

async function pollDashboard() {
  clearTimeout(state.dashTimer);
  if (state.dashBusy) return; // the request in flight schedules the next one
  state.dashBusy = true;
  try {
    const dash = await api('api/dashboard');
    ts2c.dashboard = dash;
    renderDashboard(dash);
    $('dash-info').textContent = 'updated ' + new Date().toLocaleTimeString();
  } catch (err) {
    if (!(err instanceof AuthError)) $('dash-info').textContent = 'dashboard unavailable: ' + err.message;
  }
  state.dashBusy = false;
  updateStatus();
  // After a 401, polling resumes once a new token is entered.
  if (!state.awaitingToken) state.dashTimer = setTimeout(pollDashboard, DASH_PERIOD_MS);
}

/** Points [step, field] of a row list, skipping rows where either is missing. */
function series(rows, field) {
  const out = [];
  for (const r of rows || []) {
    const x = num(r && r.step), y = num(r && r[field]);
    if (x !== null && y !== null) out.push([x, y]);
  }
  return out;
}

function renderDashboard(dash) {
  dash = dash || {};
  const evals = dash.evals || [], train = dash.train || [];
  const teacher = num(dash.teacher_reward);
  const line = (name, color, rows, field) => ({ name, color, points: series(rows, field) });
  const chart = (id, title, yLabel, lines, hlines = []) =>
    drawChart($(id), { title, xLabel: 'env step', yLabel, series: lines, hlines });
  chart('chart-test-reward', 'Test reward', 'reward', [line('student', COLORS.student, evals, 'test_reward')],
    teacher === null ? [] : [{ name: 'teacher', color: COLORS.teacher, value: teacher }]);
  chart('chart-train-cost', 'Training cost', 'cost', [line('train cost', '#f87171', train, 'train_cost')]);
  chart('chart-takeover', 'Takeover rate', 'rate', [
    line('total', '#e5e7eb', train, 'takeover_rate'),
    line('value gap', '#f59e0b', train, 'value_gap_rate'),
    line('uncertainty', '#a78bfa', train, 'uncertainty_rate'),
  ]);
  chart('chart-alpha', 'Entropy temperature α', 'alpha', [line('alpha', '#38bdf8', train, 'alpha')]);
  chart('chart-losses', 'Losses', 'loss', [
    line('critic', '#f472b6', train, 'critic_loss'),
    line('actor', '#facc15', train, 'actor_loss'),
  ]);
  renderLearner(dash.learner);
  renderWorkers(dash.workers);
}

/** Evenly spaced round tick values covering [lo, hi]. */
function niceTicks(lo, hi, count) {
  const raw = (hi - lo) / Math.max(1, count);
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const norm = raw / mag;
  const step = (norm < 1.5 ? 1 : norm < 3 ? 2 : norm < 7 ? 5 : 10) * mag;
  const start = Math.floor(lo / step) * step;
  // Counted steps (not v += step) so float rounding can never stall the loop.
  const n = Math.min(100, Math.round((Math.ceil(hi / step) * step - start) / step));
  const ticks = [];
  for (let i = 0; i <= n; i++) ticks.push(+(start + i * step).toPrecision(12));
  return { ticks, step };
}

/** [min, max] by a loop: spreading long arrays into Math.min can overflow the stack. */
function extent(values) {
  let lo = Infinity, hi = -Infinity;
  for (const v of values) [lo, hi] = [Math.min(lo, v), Math.max(hi, v)];
  return [lo, hi];
}

/** Widens a degenerate range so a flat line or a single point still gets axes. */
function padRange(lo, hi) {
  if (hi - lo > 1e-9 * Math.max(Math.abs(lo), Math.abs(hi))) return [lo, hi];
  const d = Math.abs(lo) > 0 ? Math.abs(lo) * 0.1 : 1;
  return [lo - d, hi + d];
}

/** A line chart: title, legend row, axes with numbered ticks, axis labels, lines and
 * dashed horizontal reference lines. data-points counts the series' points only. */
function drawChart(canvas, spec) {
  const { ctx, w, h } = fitCanvas(canvas);
  ctx.clearRect(0, 0, w, h);
  const pad = { l: 58, r: 12, t: 40, b: 38 };
  const all = spec.series.flatMap((s) => s.points);
  canvas.dataset.points = String(all.length);
  text(ctx, spec.title, 8, 16, { font: '600 13px', base: 'alphabetic' });
  drawLegend(ctx, w, [...spec.series, ...spec.hlines.map((l) => ({ ...l, dashed: true }))]);
  if (all.length === 0) {
    text(ctx, 'waiting for data', w / 2, h / 2 + 10, { color: COLORS.muted, font: '14px', align: 'center', base: 'middle' });
    return;
  }
  const [xmin, xmax] = padRange(...extent(all.map((p) => p[0]))); // x spans the data exactly
  const [ylo, yhi] = padRange(...extent(all.map((p) => p[1]).concat(spec.hlines.map((l) => l.value))));
  const pw = w - pad.l - pad.r, ph = h - pad.t - pad.b;
  const xt = niceTicks(xmin, xmax, Math.max(2, Math.floor(pw / 80)));
  const yt = niceTicks(ylo, yhi, Math.max(2, Math.floor(ph / 30)));
  const ymin = yt.ticks[0], ymax = yt.ticks[yt.ticks.length - 1]; // y snaps to round ticks
  const sx = (x) => pad.l + ((x - xmin) / (xmax - xmin)) * pw;
  const sy = (y) => pad.t + ph - ((y - ymin) / (ymax - ymin)) * ph;

  drawAxes(ctx, pad, pw, ph, xt, yt, sx, sy, xmin, xmax);
  text(ctx, spec.xLabel, pad.l + pw / 2, h - 3, { color: COLORS.muted, font: '11px', align: 'center', base: 'bottom' });
  ctx.save();
  ctx.translate(12, pad.t + ph / 2);
  ctx.rotate(-Math.PI / 2);
  text(ctx, spec.yLabel, 0, 0, { color: COLORS.muted, font: '11px', align: 'center', base: 'middle' });
  ctx.restore();

  ctx.save();
  ctx.beginPath();
  ctx.rect(pad.l, pad.t - 4, pw + 4, ph + 8);
  ctx.clip();
  for (const l of spec.hlines) strokeLine(ctx, [[pad.l, sy(l.value)], [pad.l + pw, sy(l.value)]], l.color, 1.5, [6, 4]);
  for (const s of spec.series) plotLine(ctx, s.points.map(([x, y]) => [sx(x), sy(y)]), s.color);
  ctx.restore();
}

function plotLine(ctx, pts, color) {
  if (pts.length === 0) return;
  strokeLine(ctx, pts, color, 1.6);
  // Sparse data (a few evaluations): mark each point so a lone one is visible.
  if (pts.length <= 40) for (const [x, y] of pts) disc(ctx, x, y, 2.5, color);
}

function drawAxes(ctx, pad, pw, ph, xt, yt, sx, sy, xmin, xmax) {
  const label = { color: COLORS.muted, font: '11px' };
  for (const v of yt.ticks) {
    const y = Math.round(sy(v)) + 0.5;
    strokeLine(ctx, [[pad.l, y], [pad.l + pw, y]], COLORS.grid, 1);
    text(ctx, fmtTick(v, yt.step), pad.l - 6, y, { ...label, align: 'right', base: 'middle' });
  }
  for (const v of xt.ticks) {
    if (v < xmin - 1e-9 || v > xmax + 1e-9) continue;
    const x = Math.round(sx(v)) + 0.5;
    strokeLine(ctx, [[x, pad.t + ph], [x, pad.t + ph + 4]], COLORS.axis, 1);
    text(ctx, fmtTick(v, xt.step), x, pad.t + ph + 6, { ...label, align: 'center' });
  }
  const bottom = pad.t + ph + 0.5;
  strokeLine(ctx, [[pad.l + 0.5, pad.t], [pad.l + 0.5, bottom], [pad.l + pw, bottom]], COLORS.axis, 1);
}

/** Legend entries right-aligned on the row under the title, outside the plot area. */
function drawLegend(ctx, w, entries) {
  ctx.font = '11px system-ui, sans-serif';
  const widths = entries.map((e) => 26 + ctx.measureText(e.name).width);
  let x = w - 8 - widths.reduce((a, b) => a + b, 0);
  entries.forEach((e, i) => {
    strokeLine(ctx, [[x, 30], [x + 16, 30]], e.color, 2, e.dashed ? [4, 3] : []);
    text(ctx, e.name, x + 20, 30, { font: '11px', base: 'middle' });
    x += widths[i];
  });
}

function renderLearner(learner) {
  const dl = $('learner');
  dl.innerHTML = '';
  const fields = learner ? [
    ['updates', learner.updates], ['env steps', learner.env_steps],
    ['replay size', learner.replay_len], ['policy version', learner.policy_version],
    ['alpha', learner.alpha], ['critic loss', learner.critic_loss],
    ['actor loss', learner.actor_loss], ['finished', learner.finished ? 'yes' : 'no'],
    // Stored transitions marked as a person's: their action, or their takeover key.
    ['person\'s actions stored', learner.human_actions],
    ['person\'s takeovers stored', learner.human_takeovers],
  ] : [['learner', 'waiting for data']];
  for (const [name, value] of fields) {
    const box = dl.appendChild(document.createElement('div'));
    box.appendChild(document.createElement('dt')).textContent = name;
    box.appendChild(document.createElement('dd')).textContent = typeof value === 'string' ? value : fmt(value);
  }
}

function renderWorkers(workers) {
  const body = $('workers').tBodies[0];
  const ids = Object.keys(workers || {}).sort((a, b) => (+a - +b) || a.localeCompare(b));
  body.innerHTML = ids.length ? '' : '<tr><td colspan="6" class="muted">waiting for data</td></tr>';
  for (const id of ids) {
    const wk = workers[id] || {};
    const steps = num(wk.steps), tk = num(wk.takeovers);
    const rate = steps ? ((100 * (tk || 0)) / steps).toFixed(1) : '–';
    const row = body.insertRow();
    for (const cell of [id, fmt(steps), fmt(tk), rate, fmt(wk.episodes), fmt(wk.policy_version)]) {
      row.insertCell().textContent = cell;
    }
  }
}

// ---------------------------------------------------------------- start

function start() {
  $('token-form').addEventListener('submit', onTokenSubmit);
  $('sel-worker').addEventListener('change', onSelectionChange);
  $('sel-env').addEventListener('change', onSelectionChange);
  $('teach').addEventListener('click', toggleTeach);
  $('sel-replay').addEventListener('change', onReplaySelect);
  $('replay-play').addEventListener('click', () => setReplayPlaying(!(state.replay && state.replay.playing)));
  $('replay-pos').addEventListener('input', onReplaySeek);
  $('replay-pos').addEventListener('pointerdown', onScrubStart);
  $('replay-pos').addEventListener('change', onScrubEnd);
  window.addEventListener('pointerup', onScrubEnd);
  // Let go outside the window, or the pointer taken away: the slider is not held any more.
  window.addEventListener('pointercancel', onScrubEnd);
  window.addEventListener('blur', onScrubEnd);
  window.addEventListener('keydown', onKey);
  window.addEventListener('keyup', onKey);
  window.addEventListener('blur', onBlur);
  document.addEventListener('visibilitychange', onVisibilityChange);
  // The charts keep their last data: redraw them at the new size.
  window.addEventListener('resize', () => renderDashboard(ts2c.dashboard));
  renderDashboard(null);
  updateStatus();
  updateTeachUi();
  showReplayMode();
  requestAnimationFrame(renderLoop);
  boot();
}

start();
