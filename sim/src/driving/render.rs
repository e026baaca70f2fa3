//! Top-down rendering of driving scenes to PNG frames and animated GIFs, with a
//! hand-rolled rasteriser (polygons, lines, a 3x5 bitmap font) on a fixed palette.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use super::env::{DrivingConfig, DrivingEnv, DrivingInfo};
use super::map::Map;
use super::scene::{AgentKind, Lidar, Scene};
use super::teacher::Teacher;
use crate::env::BatchedEnv;
use crate::error::{Error, Result};

/// The palette every frame is drawn in (RGB), indexed by [`Color`].
pub const PALETTE: [[u8; 3]; 14] = [
    [58, 84, 60],    // grass
    [82, 82, 88],    // road
    [235, 235, 235], // lane line
    [240, 200, 60],  // road edge
    [60, 220, 90],   // ego
    [70, 130, 230],  // traffic car
    [150, 190, 250], // slow traffic car
    [200, 50, 50],   // broken-down car
    [255, 140, 20],  // cone
    [255, 110, 150], // lidar
    [255, 255, 255], // text
    [16, 16, 16],    // text background
    [90, 230, 120],  // destination
    [255, 40, 40],   // crash
];

/// A palette entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Color {
    /// Off-road ground.
    Grass = 0,
    /// Asphalt.
    Road,
    /// Dashed lane lines.
    Lane,
    /// Solid road edges.
    Edge,
    /// The ego car.
    Ego,
    /// A traffic car.
    Car,
    /// A slow traffic car (desired speed under 6 m/s).
    SlowCar,
    /// A broken-down car.
    Broken,
    /// A cone.
    Cone,
    /// Lidar beams that hit something.
    Lidar,
    /// Text.
    Text,
    /// Text background.
    TextBg,
    /// The destination line.
    Dest,
    /// Crash highlight.
    Crash,
}

/// How frames are drawn.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RenderConfig {
    /// Frame width (px). Default 400.
    pub width: usize,
    /// Frame height (px). Default 400.
    pub height: usize,
    /// Scale (px per m). Default 4 (a 100 m square around the ego).
    pub scale: f32,
    /// Draw the lidar beams that hit something. Default true.
    pub lidar: bool,
    /// Keep one frame of every this many steps in a recording. Default 2.
    pub every: usize,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            width: 400,
            height: 400,
            scale: 4.0,
            lidar: true,
            every: 2,
        }
    }
}

/// A palette-indexed image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    /// Width (px).
    pub width: usize,
    /// Height (px).
    pub height: usize,
    /// Palette indices, row-major from the top-left.
    pub pixels: Vec<u8>,
}

impl Frame {
    pub(crate) fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            pixels: vec![Color::Grass as u8; width * height],
        }
    }

    /// Fills a polygon given in pixel coordinates (even-odd rule, pixel centres).
    fn fill_polygon(&mut self, pts: &[[f32; 2]], color: Color) {
        if pts.len() < 3 {
            return;
        }
        let (mut y0, mut y1) = (f32::INFINITY, f32::NEG_INFINITY);
        for p in pts {
            y0 = y0.min(p[1]);
            y1 = y1.max(p[1]);
        }
        let ys = (y0.floor().max(0.0)) as usize;
        let ye = (y1.ceil().min(self.height as f32)) as usize;
        let mut xs: Vec<f32> = Vec::with_capacity(pts.len());
        for y in ys..ye {
            let yc = y as f32 + 0.5;
            xs.clear();
            for k in 0..pts.len() {
                let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
                if (a[1] <= yc) != (b[1] <= yc) {
                    xs.push(a[0] + (yc - a[1]) / (b[1] - a[1]) * (b[0] - a[0]));
                }
            }
            xs.sort_by(f32::total_cmp);
            for pair in xs.chunks_exact(2) {
                let xa = (pair[0] - 0.5).ceil().max(0.0) as usize;
                let xb = ((pair[1] - 0.5).floor() + 1.0).clamp(0.0, self.width as f32) as usize;
                if xa < xb {
                    self.pixels[y * self.width + xa..y * self.width + xb].fill(color as u8);
                }
            }
        }
    }

    /// Draws a line of `width` pixels between two pixel positions.
    pub(crate) fn line(&mut self, a: [f32; 2], b: [f32; 2], width: f32, color: Color) {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = (dx * dx + dy * dy).sqrt().max(1e-3);
        let (nx, ny) = (-dy / len * 0.5 * width, dx / len * 0.5 * width);
        self.fill_polygon(
            &[
                [a[0] + nx, a[1] + ny],
                [b[0] + nx, b[1] + ny],
                [b[0] - nx, b[1] - ny],
                [a[0] - nx, a[1] - ny],
            ],
            color,
        );
    }

    /// Writes `text` with its top-left corner at pixel `(x, y)`, `scale` pixels per font dot.
    pub(crate) fn text(&mut self, x: usize, y: usize, text: &str, scale: usize, color: Color) {
        let mut cx = x;
        for ch in text.chars() {
            let g = glyph(ch.to_ascii_uppercase());
            for row in 0..5 {
                for col in 0..3 {
                    if g >> (14 - (row * 3 + col)) & 1 == 1 {
                        for py in 0..scale {
                            for px in 0..scale {
                                let (xx, yy) = (cx + col * scale + px, y + row * scale + py);
                                if xx < self.width && yy < self.height {
                                    self.pixels[yy * self.width + xx] = color as u8;
                                }
                            }
                        }
                    }
                }
            }
            cx += 4 * scale;
        }
    }

    /// Fills a pixel rectangle.
    pub(crate) fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, color: Color) {
        for yy in y..(y + h).min(self.height) {
            let row = yy * self.width;
            self.pixels[row + x.min(self.width)..row + (x + w).min(self.width)].fill(color as u8);
        }
    }

    /// The frame as RGB bytes.
    pub fn to_rgb(&self) -> Vec<u8> {
        self.pixels
            .iter()
            .flat_map(|&i| PALETTE[usize::from(i)])
            .collect()
    }
}

/// A 3x5 glyph as 15 bits, top row first, left column first.
fn glyph(c: char) -> u16 {
    match c {
        '0' => 0b111_101_101_101_111,
        '1' => 0b010_110_010_010_111,
        '2' => 0b111_001_111_100_111,
        '3' => 0b111_001_111_001_111,
        '4' => 0b101_101_111_001_001,
        '5' => 0b111_100_111_001_111,
        '6' => 0b111_100_111_101_111,
        '7' => 0b111_001_010_010_010,
        '8' => 0b111_101_111_101_111,
        '9' => 0b111_101_111_001_111,
        'A' => 0b010_101_111_101_101,
        'B' => 0b110_101_110_101_110,
        'C' => 0b111_100_100_100_111,
        'D' => 0b110_101_101_101_110,
        'E' => 0b111_100_110_100_111,
        'F' => 0b111_100_110_100_100,
        'G' => 0b111_100_101_101_111,
        'H' => 0b101_101_111_101_101,
        'I' => 0b111_010_010_010_111,
        'K' => 0b101_110_100_110_101,
        'L' => 0b100_100_100_100_111,
        'M' => 0b101_111_111_101_101,
        'N' => 0b110_101_101_101_101,
        'O' => 0b111_101_101_101_111,
        'P' => 0b111_101_111_100_100,
        'R' => 0b110_101_110_101_101,
        'S' => 0b111_100_111_001_111,
        'T' => 0b111_010_010_010_010,
        'U' => 0b101_101_101_101_111,
        'V' => 0b101_101_101_101_010,
        'W' => 0b101_101_111_111_101,
        'Y' => 0b101_101_010_010_010,
        '.' => 0b000_000_000_000_010,
        '-' => 0b000_000_111_000_000,
        '+' => 0b000_010_111_010_000,
        ':' => 0b000_010_000_010_000,
        '/' => 0b001_001_010_100_100,
        '%' => 0b101_001_010_100_101,
        _ => 0,
    }
}

/// World-to-pixel transform of a frame centred on a point, north up.
struct Camera {
    centre: [f32; 2],
    scale: f32,
    half: [f32; 2],
}

impl Camera {
    fn px(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.half[0] + (p[0] - self.centre[0]) * self.scale,
            self.half[1] - (p[1] - self.centre[1]) * self.scale,
        ]
    }

    /// Half the frame's diagonal in metres.
    fn radius(&self) -> f32 {
        self.half[0].hypot(self.half[1]) / self.scale
    }
}

/// Corners of a box at `centre` with `heading` and half extents, in pixels.
fn box_px(cam: &Camera, centre: [f32; 2], heading: f32, hl: f32, hw: f32) -> [[f32; 2]; 4] {
    let (s, c) = heading.sin_cos();
    let corner = |a: f32, b: f32| cam.px([centre[0] + c * a - s * b, centre[1] + s * a + c * b]);
    [
        corner(hl, hw),
        corner(-hl, hw),
        corner(-hl, -hw),
        corner(hl, -hw),
    ]
}

fn draw_road(frame: &mut Frame, cam: &Camera, map: &Map) {
    const STEP: f32 = 2.0;
    let hw = map.half_width();
    let reach = cam.radius() + hw + STEP;
    let near = |s: f32| {
        let (p, _) = map.pose(s, 0.0);
        (p[0] - cam.centre[0]).hypot(p[1] - cam.centre[1]) < reach
    };
    let n = (map.length() / STEP).ceil() as usize;
    let at = |k: usize| (k as f32 * STEP).min(map.length());
    for k in 0..n {
        let (s0, s1) = (at(k), at(k + 1));
        if !near(s0) && !near(s1) {
            continue;
        }
        let q = [
            map.pose(s0, hw).0,
            map.pose(s1, hw).0,
            map.pose(s1, -hw).0,
            map.pose(s0, -hw).0,
        ]
        .map(|p| cam.px(p));
        frame.fill_polygon(&q, Color::Road);
    }
    let w = (0.15 * cam.scale).max(1.0);
    for k in 0..n {
        let (s0, s1) = (at(k), at(k + 1));
        if !near(s0) && !near(s1) {
            continue;
        }
        for edge in [-hw, hw] {
            frame.line(
                cam.px(map.pose(s0, edge).0),
                cam.px(map.pose(s1, edge).0),
                w * 1.5,
                Color::Edge,
            );
        }
        // Dashes of 2 m every 4 m.
        if k % 2 == 0 {
            for lane in 1..map.lanes {
                let d = -hw + map.lane_width * lane as f32;
                frame.line(
                    cam.px(map.pose(s0, d).0),
                    cam.px(map.pose(s1, d).0),
                    w,
                    Color::Lane,
                );
            }
        }
    }
    let ds = 1.0;
    let q = [
        map.pose(map.dest_s, hw).0,
        map.pose(map.dest_s + ds, hw).0,
        map.pose(map.dest_s + ds, -hw).0,
        map.pose(map.dest_s, -hw).0,
    ]
    .map(|p| cam.px(p));
    frame.fill_polygon(&q, Color::Dest);
}

/// Draws `scene` centred on the ego, with its lidar (when `cfg.lidar`) and, given `info`,
/// the step's reward, cost and flags as text.
pub fn render_frame(
    scene: &Scene,
    lidar: &Lidar,
    info: Option<&DrivingInfo>,
    cfg: &RenderConfig,
) -> Frame {
    let mut frame = Frame::new(cfg.width, cfg.height);
    let (p, psi, ..) = scene.ego_kinematics();
    let cam = Camera {
        centre: p,
        scale: cfg.scale,
        half: [0.5 * cfg.width as f32, 0.5 * cfg.height as f32],
    };
    draw_road(&mut frame, &cam, &scene.map);
    for a in scene.agents.iter().filter(|a| a.active) {
        let (c, h) = scene.map.pose(a.s, a.d);
        if (c[0] - p[0]).hypot(c[1] - p[1]) > cam.radius() + 5.0 {
            continue;
        }
        let color = match a.kind {
            AgentKind::Car if a.v0 < 6.0 => Color::SlowCar,
            AgentKind::Car => Color::Car,
            AgentKind::BrokenCar => Color::Broken,
            AgentKind::Cone => Color::Cone,
        };
        frame.fill_polygon(&box_px(&cam, c, h, a.half_length, a.half_width), color);
    }
    if cfg.lidar {
        let mut beams = vec![1.0; lidar.beams];
        lidar.scan(scene, &mut beams);
        for (k, r) in beams.iter().enumerate().filter(|(_, r)| **r < 1.0) {
            let a = psi + std::f32::consts::TAU * k as f32 / lidar.beams as f32;
            let end = [
                p[0] + a.cos() * r * lidar.range,
                p[1] + a.sin() * r * lidar.range,
            ];
            frame.line(cam.px(p), cam.px(end), 1.0, Color::Lidar);
        }
    }
    let crashed = info.is_some_and(|i| i.crash_vehicle || i.crash_object);
    let vc = &scene.vehicle;
    frame.fill_polygon(
        &box_px(&cam, p, psi, vc.half_length, vc.half_width),
        if crashed { Color::Crash } else { Color::Ego },
    );
    // A nose mark shows the heading.
    let nose = box_px(
        &cam,
        [
            p[0] + psi.cos() * vc.half_length * 0.7,
            p[1] + psi.sin() * vc.half_length * 0.7,
        ],
        psi,
        0.3,
        vc.half_width * 0.8,
    );
    frame.fill_polygon(&nose, Color::TextBg);
    if let Some(i) = info {
        let lines = [
            format!("SEED {} STEP {}", i.scene_seed, i.steps),
            format!("R {:+.2} C {:.0}", i.reward, i.cost),
            format!(
                "V {:.1} M/S  ROUTE {:.0}%",
                i.speed,
                100.0 * i.route_completion
            ),
            match (
                i.arrive_dest,
                i.out_of_road,
                i.crash_vehicle,
                i.crash_object,
            ) {
                (true, ..) => "ARRIVED".to_string(),
                (_, true, ..) => "OFF ROAD".to_string(),
                (_, _, true, _) => "CRASH CAR".to_string(),
                (_, _, _, true) => "CRASH OBJECT".to_string(),
                _ => String::new(),
            },
        ];
        let scale = 2;
        let h = lines.iter().filter(|l| !l.is_empty()).count() * 6 * scale + 2 * scale;
        let w = lines.iter().map(|l| l.len()).max().unwrap_or(0) * 4 * scale + 2 * scale;
        frame.rect(0, 0, w, h, Color::TextBg);
        for (k, l) in lines.iter().filter(|l| !l.is_empty()).enumerate() {
            frame.text(
                2 * scale,
                2 * scale + k * 6 * scale,
                l,
                scale,
                if k == 3 { Color::Crash } else { Color::Text },
            );
        }
    }
    frame
}

/// Writes one frame as an RGB PNG.
///
/// # Errors
/// [`Error::Io`] when the file cannot be written, [`Error::Encode`] when encoding fails.
pub fn save_png(frame: &Frame, path: &Path) -> Result<()> {
    let file = BufWriter::new(File::create(path)?);
    let mut enc = png::Encoder::new(file, frame.width as u32, frame.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc
        .write_header()
        .map_err(|e| Error::Encode(e.to_string()))?;
    w.write_image_data(&frame.to_rgb())
        .map_err(|e| Error::Encode(e.to_string()))?;
    w.finish().map_err(|e| Error::Encode(e.to_string()))
}

/// Writes frames as a looping GIF, `delay_cs` hundredths of a second per frame.
///
/// # Errors
/// [`Error::InvalidConfig`] for no frames or frames of different sizes, [`Error::Io`]
/// or [`Error::Encode`] when writing fails.
pub fn save_gif(frames: &[Frame], delay_cs: u16, path: &Path) -> Result<()> {
    let Some(first) = frames.first() else {
        return Err(Error::InvalidConfig(
            "a GIF needs at least one frame".into(),
        ));
    };
    if frames
        .iter()
        .any(|f| f.width != first.width || f.height != first.height)
        || first.width > 65535
        || first.height > 65535
    {
        return Err(Error::InvalidConfig(
            "GIF frames must share one size under 65536 px".into(),
        ));
    }
    let (w, h) = (first.width as u16, first.height as u16);
    let palette: Vec<u8> = PALETTE
        .iter()
        .flatten()
        .copied()
        .chain(std::iter::repeat_n(0, 3 * (16 - PALETTE.len())))
        .collect();
    let file = BufWriter::new(File::create(path)?);
    let enc_err = |e: gif::EncodingError| Error::Encode(e.to_string());
    let mut enc = gif::Encoder::new(file, w, h, &palette).map_err(enc_err)?;
    enc.set_repeat(gif::Repeat::Infinite).map_err(enc_err)?;
    for f in frames {
        let mut frame = gif::Frame::from_indexed_pixels(w, h, f.pixels.clone(), None);
        frame.delay = delay_cs;
        enc.write_frame(&frame).map_err(enc_err)?;
    }
    Ok(())
}

/// Renders scene `seed` at its start (no step info) to a PNG.
///
/// # Errors
/// As [`DrivingEnv::build_scene`] and [`save_png`].
pub fn render_png(
    cfg: &DrivingConfig,
    seed: u64,
    render: &RenderConfig,
    path: &Path,
) -> Result<()> {
    let scene = DrivingEnv::build_scene(cfg, seed)?;
    let lidar = Lidar::new(super::obs::LIDAR.len(), 50.0);
    save_png(&render_frame(&scene, &lidar, None, render), path)
}

/// Who drove a step of a shared-control episode, for the frame's banner.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Control {
    /// One driver alone: no banner.
    Alone,
    /// The student kept control.
    Student,
    /// The teacher took over; the text says why (the rule's branch).
    Teacher(String),
}

impl Frame {
    /// Marks who drove: a banner along the bottom (green for the student,
    /// red with the reason for the teacher) and, under the teacher, a red border.
    pub fn mark_control(&mut self, control: &Control) {
        let scale = 2;
        let (text, bg) = match control {
            Control::Alone => return,
            Control::Student => ("STUDENT".to_string(), Color::Ego),
            Control::Teacher(why) => (format!("TEACHER: {why}"), Color::Crash),
        };
        let h = 6 * scale + 2 * scale;
        let y = self.height.saturating_sub(h);
        let w = text.len() * 4 * scale + 2 * scale;
        self.rect(0, y, w, h, bg);
        self.text(2 * scale, y + 2 * scale, &text, scale, Color::TextBg);
        if matches!(control, Control::Teacher(_)) {
            let b = 4;
            let (width, height) = (self.width, self.height);
            self.rect(0, 0, width, b, Color::Crash);
            self.rect(0, height.saturating_sub(b), width, b, Color::Crash);
            self.rect(0, 0, b, height, Color::Crash);
            self.rect(width.saturating_sub(b), 0, b, height, Color::Crash);
        }
    }
}

/// What a recorded episode was.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// Every `render.every`-th frame and the last one.
    pub frames: Vec<Frame>,
    /// Steps driven.
    pub steps: usize,
    /// Steps under the teacher ([`Control::Teacher`]).
    pub teacher_steps: usize,
    /// The last step's info (how the episode ended).
    pub last: DrivingInfo,
}

/// Drives scene `seed` for one episode with `drive`, which writes each step's
/// action from the scene and the observation and says who drove, and records it.
///
/// # Errors
/// As [`DrivingEnv::new`] and [`DrivingEnv::reset_scene`], and `drive`'s.
pub fn record_shared_episode<E: From<Error>>(
    cfg: &DrivingConfig,
    seed: u64,
    render: &RenderConfig,
    mut drive: impl FnMut(&Scene, &[f32], &mut [f32]) -> std::result::Result<Control, E>,
) -> std::result::Result<Recording, E> {
    let mut env = DrivingEnv::new(
        1,
        DrivingConfig {
            seeds: seed..seed + 1,
            ..cfg.clone()
        },
    )?;
    let mut obs = vec![0.0; super::obs::OBS_DIM];
    env.reset(seed, &mut obs);
    env.reset_scene(0, seed, &mut obs)?;
    let mut frames = vec![render_frame(
        env.scene(0),
        env.lidar(),
        Some(env.last_info(0)),
        render,
    )];
    let mut action = [0.0f32; 2];
    let mut teacher_steps = 0;
    for step in 1.. {
        let control = drive(env.scene(0), &obs, &mut action)?;
        teacher_steps += usize::from(matches!(control, Control::Teacher(_)));
        let info = env.step_env(0, action, &mut obs)?;
        let ended = info.terminated || info.truncated;
        if ended || step % render.every.max(1) == 0 {
            let mut frame = render_frame(env.scene(0), env.lidar(), Some(&info), render);
            frame.mark_control(&control);
            frames.push(frame);
        }
        if ended {
            return Ok(Recording {
                frames,
                steps: step,
                teacher_steps,
                last: info,
            });
        }
    }
    unreachable!("the loop returns when the episode ends")
}

/// Drives scene `seed` with `teacher` for one episode and returns every
/// `render.every`-th frame (and the last one).
///
/// # Errors
/// As [`DrivingEnv::new`] and [`DrivingEnv::reset_scene`].
pub fn record_episode(
    cfg: &DrivingConfig,
    seed: u64,
    teacher: &mut dyn Teacher,
    render: &RenderConfig,
) -> Result<Vec<Frame>> {
    teacher.reset();
    let recording = record_shared_episode(cfg, seed, render, |scene, _, action| {
        teacher.act(scene, action);
        Ok::<_, Error>(Control::Alone)
    })?;
    Ok(recording.frames)
}

/// [`record_episode`] written as a GIF at real time (0.1 s per step).
///
/// # Errors
/// As [`record_episode`] and [`save_gif`].
pub fn render_gif(
    cfg: &DrivingConfig,
    seed: u64,
    teacher: &mut dyn Teacher,
    render: &RenderConfig,
    path: &Path,
) -> Result<usize> {
    let frames = record_episode(cfg, seed, teacher, render)?;
    let delay = (10 * render.every.max(1)).min(usize::from(u16::MAX)) as u16;
    save_gif(&frames, delay, path)?;
    Ok(frames.len())
}
