//! `ts2c web`: a page that joins a run over zenoh for people to look at it:
//! a live view of one env (the scenes its worker publishes while someone
//! watches, with the arbiter's decision at each step) and a dashboard of the
//! run's curves. An HTTP server (axum) with the page's files embedded in the
//! binary (plain JavaScript, no build step); what it serves is in docs/web.md.

mod dashboard;
pub mod recordings;
pub mod teach;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

use crate::error::{Result, ServiceError};
use crate::grpc::{GrpcSecurity, TokenCheck};
use crate::run::TrainConfig;
use crate::stop::Stop;
use crate::zenoh::Keys;
use crate::zenoh::pubsub::transport;
pub use dashboard::Dashboard;
pub use recordings::Recordings;

/// The page's files, served as they are.
const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// The fastest a viewer is sent scenes (a worker may step far faster).
const MAX_SCENE_RATE_HZ: f64 = 30.0;

/// Scenes a viewer's subscriber keeps while the socket sends (the oldest go first).
const SCENE_QUEUE: usize = 64;

/// What every handler shares.
struct WebState {
    session: zenoh::Session,
    keys: Keys,
    run: serde_json::Value,
    token: TokenCheck,
    dashboard: Arc<Mutex<Dashboard>>,
    /// Where a person's answers go, when the page may teach.
    teacher: Option<teach::TeacherSlot>,
    act_dim: usize,
    /// The watched episodes, kept for replay.
    recordings: Recordings,
}

/// Serves the page for run `cfg` on `listener` until `stop`: its dashboard
/// fills from the run's zenoh keys (and its `metrics.csv`, when this host has
/// it); with a `teacher` slot (the arbiter's in this process, or a remote
/// arbiter's `Teacher.Connect`), a person at the page can teach. Watched
/// episodes are recorded into `recordings` (a folder; `None`: not kept).
///
/// # Errors
/// [`ServiceError::Transport`] when a zenoh key cannot be declared or the
/// server fails; the security's errors when its token cannot be read.
pub async fn serve_web(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    listener: tokio::net::TcpListener,
    teacher: Option<teach::TeacherSlot>,
    recordings: Option<std::path::PathBuf>,
    stop: Stop,
) -> Result<()> {
    let token = GrpcSecurity::load(&cfg.security)?.interceptor();
    let keys = Keys::new(&cfg.name);
    let dashboard = Arc::new(Mutex::new(Dashboard::from_run_dir(&cfg.run_dir())));
    let follow = dashboard::follow(session, &keys, dashboard.clone(), stop.clone()).await?;
    dashboard::score_teacher(cfg, dashboard.clone());
    let run = serde_json::json!({
        "name": cfg.name,
        "task": cfg.task.name(),
        "workers": cfg.workers,
        "num_envs": cfg.num_envs,
        "config": toml::to_string(cfg).unwrap_or_default(),
        "token_required": token.required(),
        "teaching": teacher.is_some(),
    });
    let state = Arc::new(WebState {
        session: session.clone(),
        keys,
        run,
        token,
        dashboard,
        teacher,
        act_dim: cfg.dims().1,
        recordings: Recordings::open(recordings, cfg.task.name()),
    });
    let app = axum::Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }),
        )
        .route(
            "/app.js",
            get(|| async { asset("text/javascript", APP_JS) }),
        )
        .route("/style.css", get(|| async { asset("text/css", STYLE_CSS) }))
        .route("/api/run", get(run_info))
        .route("/api/dashboard", get(dashboard_json))
        .route("/api/recordings", get(recording_list))
        .route("/api/recordings/{name}", get(recording))
        .route("/ws/live", get(live))
        .with_state(state.clone());
    let served = axum::serve(listener, app)
        .with_graceful_shutdown(stop.wait())
        .await
        .map_err(|e| ServiceError::Transport(format!("web server: {e}")));
    follow.abort();
    state.recordings.finish().await;
    served
}

/// The recordings folder of a run whose directory is `run_dir`, as
/// [`serve_web`] takes it by default.
pub fn default_recordings(run_dir: &std::path::Path) -> std::path::PathBuf {
    run_dir.join("recordings")
}

/// Binds `addr` for [`serve_web`]; warns when it is reachable from other hosts.
///
/// # Errors
/// [`ServiceError::Transport`] when `addr` cannot be bound.
pub async fn bind(addr: SocketAddr) -> Result<(tokio::net::TcpListener, SocketAddr)> {
    let (listener, local) = crate::grpc::bind(addr).await?;
    if !local.ip().is_loopback() {
        tracing::warn!(%local, "the web page is reachable from other hosts (plain HTTP)");
    }
    Ok((listener, local))
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type)], body).into_response()
}

/// The bearer token from the `authorization` header or a `token` parameter
/// (a browser's WebSocket cannot set headers).
fn admitted(
    state: &WebState,
    headers: &HeaderMap,
    query_token: Option<&str>,
) -> Result<(), Response> {
    let from_query = query_token.map(|t| format!("Bearer {t}"));
    let header = headers
        .get(header::AUTHORIZATION)
        .map(|v| v.as_bytes())
        .or(from_query.as_deref().map(str::as_bytes));
    state
        .token
        .check(header)
        .map_err(|why| (StatusCode::UNAUTHORIZED, why).into_response())
}

/// Open without a token: the page learns from it whether to ask for one.
async fn run_info(State(state): State<Arc<WebState>>) -> Response {
    axum::Json(state.run.clone()).into_response()
}

async fn dashboard_json(State(state): State<Arc<WebState>>, headers: HeaderMap) -> Response {
    if let Err(refused) = admitted(&state, &headers, None) {
        return refused;
    }
    let json = state
        .dashboard
        .lock()
        .map(|d| d.to_json())
        .unwrap_or_default();
    axum::Json(json).into_response()
}

/// The page's token, as a header or (for links and sockets) a parameter.
#[derive(serde::Deserialize)]
struct TokenParam {
    token: Option<String>,
}

async fn recording_list(
    State(state): State<Arc<WebState>>,
    headers: HeaderMap,
    Query(params): Query<TokenParam>,
) -> Response {
    if let Err(refused) = admitted(&state, &headers, params.token.as_deref()) {
        return refused;
    }
    axum::Json(state.recordings.list().await).into_response()
}

async fn recording(
    State(state): State<Arc<WebState>>,
    headers: HeaderMap,
    Path(name): Path<String>,
    Query(params): Query<TokenParam>,
) -> Response {
    if let Err(refused) = admitted(&state, &headers, params.token.as_deref()) {
        return refused;
    }
    match state.recordings.read(&name).await {
        Ok(text) => ([(header::CONTENT_TYPE, "application/x-ndjson")], text).into_response(),
        Err(Some(why)) => (StatusCode::BAD_REQUEST, why).into_response(),
        Err(None) => (StatusCode::NOT_FOUND, format!("no recording {name:?}")).into_response(),
    }
}

/// What a viewer asks to watch.
#[derive(serde::Deserialize)]
struct LiveParams {
    #[serde(default)]
    worker: usize,
    #[serde(default)]
    env: usize,
    token: Option<String>,
}

async fn live(
    State(state): State<Arc<WebState>>,
    headers: HeaderMap,
    Query(params): Query<LiveParams>,
    upgrade: WebSocketUpgrade,
) -> Response {
    if let Err(refused) = admitted(&state, &headers, params.token.as_deref()) {
        return refused;
    }
    let envs = state.run["num_envs"].as_u64().unwrap_or(0) as usize;
    let workers = state.run["workers"].as_u64().unwrap_or(0) as usize;
    if params.worker >= workers || params.env >= envs {
        let why = format!(
            "worker {} env {}: the run has {workers} workers of {envs} envs",
            params.worker, params.env
        );
        return (StatusCode::BAD_REQUEST, why).into_response();
    }
    upgrade.on_upgrade(move |socket| async move {
        if let Err(e) = watch(state, socket, params.worker, params.env).await {
            tracing::debug!(error = %e, "live view ended");
        }
    })
}

/// Holds a watch token on (worker, env) while the socket is open and forwards
/// the newest scene at most [`MAX_SCENE_RATE_HZ`] times a second; the road
/// of a scene skipped on the way goes with the next one sent. While anyone
/// watches, the env is recorded ([`Recordings`]).
async fn watch(state: Arc<WebState>, socket: WebSocket, worker: usize, env: usize) -> Result<()> {
    let key = state.keys.scene(worker, env);
    state
        .recordings
        .joined(&state.session, &key, worker, env)
        .await;
    let watched = forward_scenes(&state, socket, worker, env).await;
    state.recordings.left(worker, env).await;
    watched
}

/// [`watch`]'s loop: the newest scene to the socket, the socket's messages to the teaching.
async fn forward_scenes(
    state: &WebState,
    mut socket: WebSocket,
    worker: usize,
    env: usize,
) -> Result<()> {
    let viewer = format!("web-{}", viewer_id());
    let key = state.keys.scene(worker, env);
    let scenes = state
        .session
        .declare_subscriber(&key)
        .with(zenoh::handlers::RingChannel::new(SCENE_QUEUE))
        .await
        .map_err(transport("subscribing to the scenes"))?;
    let _token = state
        .session
        .liveliness()
        .declare_token(state.keys.watch_token(worker, env, &viewer))
        .await
        .map_err(transport("declaring the viewer's token"))?;
    // Every scene is taken in as it comes; the socket gets the newest, at most
    // MAX_SCENE_RATE_HZ a second, with the road of any skipped on the way.
    let mut send_due = tokio::time::interval(Duration::from_secs_f64(1.0 / MAX_SCENE_RATE_HZ));
    send_due.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let (mut newest, mut road): (Option<serde_json::Value>, Option<serde_json::Value>) =
        (None, None);
    let mut teaching = Teaching::default();
    loop {
        tokio::select! {
            sample = scenes.recv_async() => {
                let Ok(sample) = sample else { return Ok(()) };
                let bytes = sample.payload().to_bytes();
                let Ok(scene) = serde_json::from_slice::<serde_json::Value>(&bytes) else { continue };
                if let Some(r) = scene.get("road").filter(|r| !r.is_null()) {
                    road = Some(r.clone());
                }
                newest = Some(scene);
            }
            _ = send_due.tick(), if newest.is_some() => {
                let Some(mut scene) = newest.take() else { continue };
                if let Some(road) = road.take() {
                    scene["road"] = road;
                }
                if socket.send(Message::Text(scene.to_string().into())).await.is_err() {
                    return Ok(());
                }
            }
            message = socket.recv() => {
                match message {
                    None | Some(Err(_) | Ok(Message::Close(_))) => return Ok(()),
                    Some(Ok(Message::Text(text))) => {
                        if let Some(reply) = teaching.heard(state, &text, worker, env).await
                            && socket.send(Message::Text(reply.to_string().into())).await.is_err()
                        {
                            return Ok(());
                        }
                    }
                    Some(Ok(_)) => {}
                }
            }
        }
    }
}

/// One socket's teaching: the person's newest input and the teacher it feeds.
#[derive(Default)]
struct Teaching {
    input: teach::SharedInput,
    /// Stops the teacher task while it runs.
    running: Option<tokio::sync::oneshot::Sender<()>>,
}

impl Teaching {
    /// Takes in a message from the page; what to answer, if anything.
    async fn heard(
        &mut self,
        state: &WebState,
        text: &str,
        worker: usize,
        env: usize,
    ) -> Option<serde_json::Value> {
        let msg: serde_json::Value = serde_json::from_str(text).ok()?;
        match msg["type"].as_str()? {
            "input" => {
                let value =
                    |k: &str| msg[k].as_f64().filter(|v| v.is_finite()).unwrap_or(0.0) as f32;
                if let Ok(mut input) = self.input.lock() {
                    *input = Some(teach::HumanInput {
                        steer: value("steer"),
                        throttle: value("throttle"),
                        takeover: msg["takeover"].as_bool().unwrap_or(false),
                        at: std::time::Instant::now(),
                    });
                }
                None
            }
            "teach" if msg["on"].as_bool() == Some(true) => {
                let refuse = |message: String| {
                    Some(serde_json::json!({"type": "teaching", "on": false, "message": message}))
                };
                let Some(slot) = &state.teacher else {
                    return refuse(
                        "this page's server has no line to the arbiter: start `ts2c web` with \
                         --arbiter URL (the arbiter's gRPC), or teach from `ts2c train --set web=...`"
                            .into(),
                    );
                };
                if self.running.is_none() {
                    let connected = match slot.open().await {
                        Ok(c) => c,
                        Err(e) => return refuse(e),
                    };
                    let (stop, stopped) = tokio::sync::oneshot::channel();
                    let input = self.input.clone();
                    tokio::spawn(teach::teach(
                        connected,
                        worker,
                        env,
                        state.act_dim,
                        input,
                        stopped,
                    ));
                    self.running = Some(stop);
                }
                Some(serde_json::json!({"type": "teaching", "on": true, "message": ""}))
            }
            "teach" => {
                self.stop();
                Some(serde_json::json!({"type": "teaching", "on": false, "message": "stopped"}))
            }
            _ => None,
        }
    }

    fn stop(&mut self) {
        if let Some(stop) = self.running.take() {
            let _ = stop.send(());
        }
    }
}

impl Drop for Teaching {
    fn drop(&mut self) {
        self.stop();
    }
}

/// A name for one viewer, unique enough among a run's viewers.
fn viewer_id() -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    format!(
        "{}-{:x}-{}",
        std::process::id(),
        nanos,
        NEXT.fetch_add(1, Ordering::Relaxed)
    )
}
