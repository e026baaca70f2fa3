//! Figures in the style of the paper's: one panel per teacher (or per run),
//! mean curves with std bands over seeds, the teacher's test score as a dashed
//! line, axes with ticks and labels, a legend; PNG and SVG.
//!
//! Text is set in DejaVu Sans, bundled (`assets/fonts`, Bitstream Vera licence)
//! so that figures draw the same on a machine without system fonts.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::error::{Result, ServiceError};

/// One curve: the mean over seeds at each x, and its std (empty: no band).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub label: String,
    /// Environment steps.
    pub x: Vec<f64>,
    /// Mean at each x.
    pub mean: Vec<f64>,
    /// Std at each x (same length as `mean`), or empty.
    pub std: Vec<f64>,
}

/// One panel: its curves and an optional dashed reference line (the teacher).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Panel {
    /// Panel title (e.g. the teacher's level).
    pub title: String,
    /// The curves.
    pub series: Vec<Series>,
    /// A horizontal reference (label, y), drawn dashed.
    pub reference: Option<(String, f64)>,
}

/// A figure: panels side by side sharing axis labels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Figure {
    /// Title over all panels.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// The panels, left to right.
    pub panels: Vec<Panel>,
}

const FONT: &str = "sans-serif";
const PANEL_W: u32 = 520;
const HEIGHT: u32 = 400;

/// Colours of the curves, in order (the tab10 palette of matplotlib, which the paper's figures use).
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        let bytes = include_bytes!("../assets/fonts/DejaVuSans.ttf");
        plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(ServiceError::InvalidArgument(
            "the bundled font does not load".into(),
        ))
    }
}

fn draw_error(path: &Path, e: impl std::fmt::Display) -> ServiceError {
    ServiceError::io(path, std::io::Error::other(e.to_string()))
}

impl Figure {
    /// Writes the figure to `stem.png` and `stem.svg`.
    ///
    /// # Errors
    /// [`ServiceError::Io`] when a file cannot be drawn or written.
    pub fn write(&self, stem: &Path) -> Result<()> {
        register_font()?;
        let width = PANEL_W * self.panels.len().max(1) as u32;
        let png = stem.with_extension("png");
        let svg = stem.with_extension("svg");
        // Drawn into files of this process's own, then renamed: a reader (or a
        // second sweep drawing the same figure) never sees one half drawn. The
        // backends pick the format from the name's ending, so it stays last.
        let pid = std::process::id();
        let drawing = |path: &Path, ext: &str| {
            let mut name = path.file_stem().unwrap_or_default().to_os_string();
            name.push(format!(".{pid}.tmp.{ext}"));
            path.with_file_name(name)
        };
        let (png_tmp, svg_tmp) = (drawing(&png, "png"), drawing(&svg, "svg"));
        {
            let root = BitMapBackend::new(&png_tmp, (width, HEIGHT)).into_drawing_area();
            self.draw(&root).map_err(|e| draw_error(&png, e))?;
            root.present().map_err(|e| draw_error(&png, e))?;
        }
        {
            let root = SVGBackend::new(&svg_tmp, (width, HEIGHT)).into_drawing_area();
            self.draw(&root).map_err(|e| draw_error(&svg, e))?;
            root.present().map_err(|e| draw_error(&svg, e))?;
        }
        for (tmp, path) in [(&png_tmp, &png), (&svg_tmp, &svg)] {
            std::fs::rename(tmp, path).map_err(|e| ServiceError::io(path, e))?;
        }
        Ok(())
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, plotters::coord::Shift>,
    ) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        root.fill(&WHITE)?;
        let root = root.titled(&self.title, (FONT, 20))?;
        let areas = root.split_evenly((1, self.panels.len().max(1)));
        for (panel, area) in self.panels.iter().zip(&areas) {
            self.draw_panel(panel, area)?;
        }
        Ok(())
    }

    fn draw_panel<DB: DrawingBackend>(
        &self,
        panel: &Panel,
        area: &DrawingArea<DB, plotters::coord::Shift>,
    ) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        let (x0, x1, y0, y1) = panel.bounds();
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, (FONT, 16))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .label_style((FONT, 12))
            .axis_desc_style((FONT, 14))
            .x_labels(6)
            .y_labels(6)
            .x_label_formatter(&|x| tick_label(*x, x0.abs().max(x1.abs())))
            .y_label_formatter(&|y| tick_label(*y, y0.abs().max(y1.abs())))
            .light_line_style(WHITE.mix(0.0))
            .draw()?;
        for (i, s) in panel.series.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            if s.std.len() == s.mean.len() && !s.std.is_empty() {
                let upper =
                    s.x.iter()
                        .zip(&s.mean)
                        .zip(&s.std)
                        .map(|((x, m), d)| (*x, m + d));
                let lower =
                    s.x.iter()
                        .zip(&s.mean)
                        .zip(&s.std)
                        .map(|((x, m), d)| (*x, m - d));
                let band: Vec<(f64, f64)> = upper.chain(lower.rev()).collect();
                chart.draw_series(std::iter::once(Polygon::new(
                    band,
                    colour.mix(0.2).filled(),
                )))?;
            }
            chart
                .draw_series(LineSeries::new(
                    s.x.iter().copied().zip(s.mean.iter().copied()),
                    colour.stroke_width(2),
                ))?
                .label(&s.label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        if let Some((label, y)) = &panel.reference {
            let y = *y;
            chart
                .draw_series(DashedLineSeries::new(
                    [(x0, y), (x1, y)],
                    8,
                    5,
                    BLACK.stroke_width(2),
                ))?
                .label(label)
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(1))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font((FONT, 12))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.4))
            .draw()?;
        Ok(())
    }
}

impl Panel {
    /// The plotted range: every mean +- std and the reference, with a margin.
    fn bounds(&self) -> (f64, f64, f64, f64) {
        let xs = self.series.iter().flat_map(|s| s.x.iter().copied());
        let (mut x0, mut x1) = min_max(xs);
        let ys = self.series.iter().flat_map(|s| {
            let d = |i: usize| s.std.get(i).copied().unwrap_or(0.0);
            s.mean
                .iter()
                .enumerate()
                .flat_map(move |(i, m)| [m - d(i), m + d(i)])
        });
        let (mut y0, mut y1) = min_max(ys.chain(self.reference.iter().map(|r| r.1)));
        if !x0.is_finite() {
            (x0, x1) = (0.0, 1.0);
        }
        if !y0.is_finite() {
            (y0, y1) = (0.0, 1.0);
        }
        if x1 <= x0 {
            x1 = x0 + 1.0;
        }
        let pad = ((y1 - y0) * 0.05).max(1e-6);
        (x0, x1, y0 - pad, y1 + pad)
    }
}

fn min_max(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        })
}

/// Tick labels: `80k`, `1.2M`, `0.05`, `-350`, in one unit per axis (from the
/// axis's largest magnitude `axis`), so that `5k` stands beside `10k`, not `5000`.
fn tick_label(v: f64, axis: f64) -> String {
    let trimmed = |x: f64| {
        let s = format!("{x:.1}");
        s.strip_suffix(".0").map_or(s.clone(), str::to_string)
    };
    if v == 0.0 {
        "0".into()
    } else if axis >= 1e6 {
        format!("{}M", trimmed(v / 1e6))
    } else if axis >= 1e4 {
        format!("{}k", trimmed(v / 1e3))
    } else if v.abs() >= 100.0 || v == v.round() {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_writes_png_and_svg_with_its_labels() {
        let dir = tempfile::tempdir().unwrap();
        let fig = Figure {
            title: "Test reward".into(),
            x_label: "environment steps".into(),
            y_label: "test reward".into(),
            panels: vec![Panel {
                title: "medium teacher".into(),
                series: vec![Series {
                    label: "TS2C".into(),
                    x: vec![0.0, 10_000.0, 20_000.0],
                    mean: vec![1.0, 2.0, 3.0],
                    std: vec![0.5, 0.5, 0.5],
                }],
                reference: Some(("teacher".into(), 2.5)),
            }],
        };
        let stem = dir.path().join("test_reward");
        fig.write(&stem).unwrap();
        let png = std::fs::read(stem.with_extension("png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let svg = std::fs::read_to_string(stem.with_extension("svg")).unwrap();
        for text in [
            "Test reward",
            "medium teacher",
            "TS2C",
            "teacher",
            "environment steps",
            "20k",
        ] {
            assert!(svg.contains(text), "{text} missing from the svg");
        }
    }

    #[test]
    fn tick_labels_are_short() {
        assert_eq!(tick_label(80_000.0, 80_000.0), "80k");
        assert_eq!(tick_label(5_000.0, 80_000.0), "5k");
        assert_eq!(tick_label(2_500.0, 20_000.0), "2.5k");
        assert_eq!(tick_label(0.0, 20_000.0), "0");
        assert_eq!(tick_label(1_200_000.0, 1_200_000.0), "1.2M");
        assert_eq!(tick_label(-350.0, 600.0), "-350");
        assert_eq!(tick_label(0.05, 0.2), "0.05");
    }
}
