//! Line plots as PNG files (metric against step), drawn with the scenes' rasteriser
//! so no plotting library is needed for three curves per run.

use std::path::Path;

use crate::driving::render::{Color, Frame, save_png};
use crate::error::Result;

const W: usize = 480;
const H: usize = 300;
const LEFT: usize = 60;
const BOTTOM: usize = 30;
const TOP: usize = 26;

fn label(v: f64) -> String {
    if v.abs() >= 1000.0 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// Draws `ys` against `xs` (same length) with a title, axis ranges and a frame,
/// and writes it to `path` as PNG.
///
/// # Errors
/// What writing the PNG returns.
pub fn line_plot(title: &str, xs: &[f64], ys: &[f64], path: &Path) -> Result<()> {
    let mut f = Frame::new(W, H);
    f.rect(0, 0, W, H, Color::TextBg);
    f.text(LEFT, 8, title, 2, Color::Text);
    let (x0, x1) = (LEFT as f32, (W - 12) as f32);
    let (y0, y1) = ((H - BOTTOM) as f32, TOP as f32 + 8.0);
    f.line([x0, y0], [x1, y0], 1.0, Color::Text);
    f.line([x0, y0], [x0, y1], 1.0, Color::Text);
    let finite: Vec<(f64, f64)> = xs
        .iter()
        .zip(ys)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(x, y)| (*x, *y))
        .collect();
    if let (Some(first), Some(last)) = (finite.first(), finite.last()) {
        let (xmin, xmax) = (first.0, last.0.max(first.0 + 1e-9));
        let ymin = finite.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let ymax = finite.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let (ymin, ymax) = if ymax - ymin < 1e-9 {
            (ymin - 1.0, ymax + 1.0)
        } else {
            (ymin, ymax)
        };
        let px = |x: f64| x0 + ((x - xmin) / (xmax - xmin)) as f32 * (x1 - x0);
        let py = |y: f64| y0 - ((y - ymin) / (ymax - ymin)) as f32 * (y0 - y1);
        for w in finite.windows(2) {
            f.line(
                [px(w[0].0), py(w[0].1)],
                [px(w[1].0), py(w[1].1)],
                2.0,
                Color::Ego,
            );
        }
        for p in &finite {
            f.rect(
                px(p.0) as usize - 2,
                py(p.1) as usize - 2,
                5,
                5,
                Color::Dest,
            );
        }
        f.text(4, y1 as usize, &label(ymax), 1, Color::Text);
        f.text(4, y0 as usize - 5, &label(ymin), 1, Color::Text);
        f.text(LEFT, H - BOTTOM + 8, &label(xmin), 1, Color::Text);
        let xl = label(xmax);
        f.text(W - 12 - 4 * xl.len(), H - BOTTOM + 8, &xl, 1, Color::Text);
        f.text(W / 2 - 8, H - BOTTOM + 16, "STEP", 1, Color::Text);
    }
    save_png(&f, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png() {
        let dir = std::env::temp_dir().join(format!("ts2c-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        line_plot(
            "TEST REWARD",
            &[0.0, 1.0, 2.0],
            &[-3.0, 1.0, f64::NAN],
            &path,
        )
        .unwrap();
        assert_eq!(&std::fs::read(&path).unwrap()[1..4], b"PNG");
        line_plot("EMPTY", &[], &[], &path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
