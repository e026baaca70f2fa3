//! Backend comparison for small-MLP training / ensemble inference on CPU.
//!
//! `cargo run --release -- [--only NAME] [--threads 1,2]`
//!
//! The parent process re-runs itself once per (backend, threads) as
//! `--worker NAME --threads T` with RAYON_NUM_THREADS / MATMUL_NUM_THREADS /
//! CANDLE_NUM_THREADS set, so every measurement gets a fresh thread pool.
//! Each worker prints one JSON object per line on stdout.

#[cfg_attr(not(any(feature = "mm", feature = "gemm")), allow(dead_code))]
mod hand;
#[cfg(feature = "burn")]
mod burn_b;
#[cfg(feature = "candle")]
mod candle_b;

use std::time::{Duration, Instant};

pub const BATCH: usize = 256;
pub const OBS_ACT: usize = 259;
pub const HIDDEN: usize = 256;
pub const ENS: usize = 10;
pub const ENS_BATCH: usize = 16;
pub const LR: f64 = 1e-4;

pub const CASE_TRAIN: &str = "critic_fwd_bwd_adam_b256";
pub const CASE_ENS: &str = "ensemble10_eval_b16";

const BACKENDS: &[&str] = &[
    #[cfg(feature = "burn")]
    "burn",
    #[cfg(feature = "candle")]
    "candle",
    #[cfg(feature = "mm")]
    "mm",
    #[cfg(feature = "gemm")]
    "gemm",
];

fn scale() -> f64 {
    std::env::var("BENCH_SCALE").ok().and_then(|s| s.parse().ok()).unwrap_or(1.0)
}

/// Process CPU time (user + system) from /proc/self/stat, in seconds.
fn cpu_time() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let rest = s.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    // after ")" : state(0) ... utime is field 14 overall -> index 11 here, stime index 12
    let ut: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    let st: f64 = f.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
    (ut + st) / 100.0 // CLK_TCK is 100 on Linux x86-64
}

/// System-wide busy CPU time (all cores) from /proc/stat, in seconds.
fn sys_busy() -> f64 {
    let s = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let line = s.lines().next().unwrap_or("");
    let v: Vec<f64> = line.split_whitespace().skip(1).filter_map(|x| x.parse().ok()).collect();
    // user nice system idle iowait irq softirq steal
    let busy: f64 = v.iter().enumerate().filter(|(i, _)| *i != 3 && *i != 4 && *i < 8).map(|(_, x)| x).sum();
    busy / 100.0
}

/// Snapshot for measuring our own CPU use and everybody else's ("foreign") over a window.
struct CpuProbe {
    own: f64,
    sys: f64,
    wall: Instant,
}

impl CpuProbe {
    fn start() -> Self {
        CpuProbe { own: cpu_time(), sys: sys_busy(), wall: Instant::now() }
    }
    /// (own cores, foreign cores) averaged over the window.
    fn stop(&self) -> (f64, f64) {
        let w = self.wall.elapsed().as_secs_f64();
        let own = cpu_time() - self.own;
        let sys = sys_busy() - self.sys;
        (own / w, ((sys - own) / w).max(0.0))
    }
}

pub struct Throughput {
    pub median: f64,
    pub min: f64,
    pub max: f64,
    pub cpu_per_wall: f64,
    pub foreign: f64,
}

/// Warm up, then time several windows; report steps/s per window.
pub fn throughput(f: &mut dyn FnMut()) -> Throughput {
    let sc = scale();
    let warm = Duration::from_secs_f64(1.0 * sc);
    let window = Duration::from_secs_f64(1.0 * sc);
    let t0 = Instant::now();
    let mut n = 0;
    while t0.elapsed() < warm || n < 3 {
        f();
        n += 1;
    }
    let mut rates = Vec::new();
    let probe = CpuProbe::start();
    for _ in 0..5 {
        let t = Instant::now();
        let mut k = 0u64;
        while t.elapsed() < window || k < 3 {
            f();
            k += 1;
        }
        rates.push(k as f64 / t.elapsed().as_secs_f64());
    }
    let (cpu_per_wall, foreign) = probe.stop();
    rates.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Throughput { median: rates[rates.len() / 2], min: rates[0], max: *rates.last().unwrap(), cpu_per_wall, foreign }
}

pub struct Latency {
    pub p50_us: f64,
    pub p10_us: f64,
    pub p90_us: f64,
    pub cpu_per_wall: f64,
    pub foreign: f64,
}

/// Warm up, then time individual calls; report percentiles in microseconds.
pub fn latency(f: &mut dyn FnMut()) -> Latency {
    let sc = scale();
    let t0 = Instant::now();
    let mut n = 0;
    while t0.elapsed() < Duration::from_secs_f64(0.5 * sc) || n < 10 {
        f();
        n += 1;
    }
    let mut v = Vec::new();
    let probe = CpuProbe::start();
    let w0 = Instant::now();
    while (w0.elapsed() < Duration::from_secs_f64(2.5 * sc) || v.len() < 20) && v.len() < 200_000 {
        let t = Instant::now();
        f();
        v.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let (cpu_per_wall, foreign) = probe.stop();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let p = |q: f64| v[((v.len() - 1) as f64 * q) as usize];
    Latency { p50_us: p(0.5), p10_us: p(0.1), p90_us: p(0.9), cpu_per_wall, foreign }
}

pub fn emit_train(backend: &str, variant: &str, threads: usize, t: &Throughput) {
    println!(
        "{{\"backend\":\"{backend}\",\"variant\":\"{variant}\",\"case\":\"{CASE_TRAIN}\",\"threads\":{threads},\"value\":{:.1},\"unit\":\"steps/s\",\"min\":{:.1},\"max\":{:.1},\"cpu_per_wall\":{:.2},\"foreign_cpu\":{:.2}}}",
        t.median, t.min, t.max, t.cpu_per_wall, t.foreign
    );
}

pub fn emit_ens(backend: &str, variant: &str, threads: usize, l: &Latency) {
    println!(
        "{{\"backend\":\"{backend}\",\"variant\":\"{variant}\",\"case\":\"{CASE_ENS}\",\"threads\":{threads},\"value\":{:.1},\"unit\":\"us/call p50\",\"p10\":{:.1},\"p90\":{:.1},\"cpu_per_wall\":{:.2},\"foreign_cpu\":{:.2}}}",
        l.p50_us, l.p10_us, l.p90_us, l.cpu_per_wall, l.foreign
    );
}

#[cfg_attr(not(any(feature = "mm", feature = "gemm")), allow(dead_code))]
fn run_hand<G: hand::Gemm>(name: &str, g: &G, threads: usize) {
    let sizes = [OBS_ACT, HIDDEN, HIDDEN, 1];
    let mut mlp = hand::Mlp::new(&sizes, BATCH, 42);
    let x = hand::random_vec(BATCH * OBS_ACT, 1);
    let tgt = hand::random_vec(BATCH, 2);
    let opt = hand::Adam { lr: LR as f32, ..Default::default() };
    let mut last = 0.0;
    let t = throughput(&mut || last = mlp.train_step(g, &x, &tgt, &opt));
    assert!(last.is_finite());
    emit_train(name, "hand", threads, &t);

    let mut ens: Vec<hand::Mlp> = (0..ENS).map(|i| hand::Mlp::new(&sizes, ENS_BATCH, 100 + i as u64)).collect();
    let xs = hand::random_vec(ENS_BATCH * OBS_ACT, 3);
    let mut out = vec![0.0f32; ENS * ENS_BATCH];
    let l = latency(&mut || {
        for (i, m) in ens.iter_mut().enumerate() {
            let y = m.forward(g, &xs, ENS_BATCH);
            out[i * ENS_BATCH..(i + 1) * ENS_BATCH].copy_from_slice(y);
        }
    });
    std::hint::black_box(&out);
    emit_ens(name, "loop", threads, &l);
}

fn worker(backend: &str, threads: usize) {
    eprintln!(
        "[worker {backend} threads={threads}] rayon::current_num_threads()={}",
        rayon::current_num_threads()
    );
    match backend {
        #[cfg(feature = "burn")]
        "burn" => burn_b::run(threads),
        #[cfg(feature = "candle")]
        "candle" => candle_b::run(threads),
        #[cfg(feature = "mm")]
        "mm" => run_hand("matrixmultiply", &hand::Mm, threads),
        #[cfg(feature = "gemm")]
        "gemm" => run_hand("gemm", &hand::GemmCrate::with_threads(threads), threads),
        other => panic!("unknown or disabled backend {other}; enabled: {BACKENDS:?}"),
    }
}

/// The machine is shared: wait (up to BENCH_IDLE_WAIT_S, default 600 s) until other
/// processes use < 0.15 cores for 2 consecutive seconds before starting a worker.
fn wait_for_idle() {
    let max: f64 = std::env::var("BENCH_IDLE_WAIT_S").ok().and_then(|s| s.parse().ok()).unwrap_or(600.0);
    let t0 = Instant::now();
    let mut quiet = 0;
    while t0.elapsed().as_secs_f64() < max {
        let p = CpuProbe::start();
        std::thread::sleep(Duration::from_millis(1000));
        let (_, foreign) = p.stop();
        quiet = if foreign < 0.15 { quiet + 1 } else { 0 };
        if quiet >= 2 {
            return;
        }
    }
    eprintln!("[bench] machine still busy after {max:.0}s; measuring anyway (see foreign_cpu)");
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let threads_list: Vec<usize> = get("--threads")
        .map(|s| s.split(',').map(|t| t.parse().expect("--threads N[,M]")).collect())
        .unwrap_or(vec![1, 2]);
    if let Some(b) = get("--worker") {
        worker(&b, threads_list[0]);
        return;
    }
    let only = get("--only");
    let exe = std::env::current_exe().unwrap();
    for &b in BACKENDS {
        if only.as_deref().is_some_and(|o| o != b) {
            continue;
        }
        for &t in &threads_list {
            // Shared machine: retry a worker whose windows saw other processes using CPU.
            let attempts: usize = std::env::var("BENCH_ATTEMPTS").ok().and_then(|s| s.parse().ok()).unwrap_or(3);
            for attempt in 1..=attempts {
                wait_for_idle();
                let out = std::process::Command::new(&exe)
                    .args(["--worker", b, "--threads", &t.to_string()])
                    .env("RAYON_NUM_THREADS", t.to_string())
                    .env("MATMUL_NUM_THREADS", t.to_string())
                    .env("CANDLE_NUM_THREADS", t.to_string())
                    .stderr(std::process::Stdio::inherit())
                    .output()
                    .expect("spawn worker");
                assert!(out.status.success(), "worker {b} threads={t} failed: {}", out.status);
                let text = String::from_utf8_lossy(&out.stdout);
                let mut worst: f64 = 0.0;
                for line in text.lines() {
                    if let Some(v) = line.split("\"foreign_cpu\":").nth(1) {
                        worst = worst.max(v.trim_end_matches('}').parse().unwrap_or(9.0));
                    }
                    println!("{},\"attempt\":{attempt}}}", line.trim_end_matches('}'));
                }
                if worst < 0.25 {
                    break;
                }
                eprintln!("[bench] {b} threads={t} attempt {attempt}: foreign_cpu up to {worst:.2}, retrying");
            }
        }
    }
}
