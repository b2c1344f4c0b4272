//! PNG figures for run reports: the subtask-composition heatmap (Figure 4 of the SDVT paper) and
//! learning curves.
//!
//! Text (titles, axis labels, cell values, legends) needs a TrueType font at run time: plotters
//! is built with `ab_glyph`, which has no system-font lookup, and embedding a font at compile
//! time would tie the build to a font file that other machines may lack. [`text_available`]
//! therefore looks for a font in `$SDVT_PLOT_FONT` and a few common locations. When none is
//! found the figures are still drawn, only without any text, so that a run on a bare machine
//! never fails for want of a font.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{ensure, Context, Result};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// The family name fonts are registered under; plotters' default text style asks for it.
const FONT_FAMILY: &str = "sans-serif";

/// Where a sans-serif TrueType font usually lives (Debian/Ubuntu, Fedora, Arch, macOS, Windows).
const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "/Library/Fonts/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Whether figures will carry text: true once a font from `$SDVT_PLOT_FONT` or
/// [`FONT_CANDIDATES`] has been registered with plotters. The search runs once per process.
pub fn text_available() -> bool {
    static FOUND: OnceLock<bool> = OnceLock::new();
    *FOUND.get_or_init(|| {
        let from_env = std::env::var_os("SDVT_PLOT_FONT").map(PathBuf::from);
        from_env.into_iter().chain(FONT_CANDIDATES.iter().map(PathBuf::from)).any(|path| {
            let Ok(bytes) = std::fs::read(&path) else { return false };
            // plotters keeps a `'static` reference to the font; leaking it is bounded because
            // the search runs once and stops at the first font that loads.
            register_font(FONT_FAMILY, FontStyle::Normal, Box::leak(bytes.into_boxed_slice())).is_ok()
        })
    })
}

/// Draws the mean subtask composition of each task as a heatmap PNG, as in Figure 4 of the
/// SDVT paper: one row per task, one column per component `y_1..y_K`, each cell the task's
/// mean weight ω on that component (in `[0, 1]`) on a sequential colour map, with the value
/// written in the cell when a font is available.
///
/// The first `train_count` rows are training tasks, the rest test tasks; a thick line
/// separates the two groups. Every row must have the same number of components.
pub fn composition_heatmap(
    path: &Path,
    title: &str,
    task_names: &[String],
    values: &[Vec<f64>],
    train_count: usize,
) -> Result<()> {
    ensure!(!values.is_empty(), "composition heatmap: no tasks");
    ensure!(
        task_names.len() == values.len(),
        "composition heatmap: {} task names for {} rows",
        task_names.len(),
        values.len()
    );
    let k = values[0].len();
    ensure!(k > 0, "composition heatmap: rows have no components");
    for (name, row) in task_names.iter().zip(values) {
        ensure!(row.len() == k, "composition heatmap: row {name:?} has {} components, the first has {k}", row.len());
        ensure!(row.iter().all(|v| v.is_finite()), "composition heatmap: row {name:?} has a non-finite value");
    }
    ensure!(
        train_count <= values.len(),
        "composition heatmap: {train_count} train tasks but only {} rows",
        values.len()
    );
    draw_heatmap(path, title, task_names, values, train_count, text_available())
        .with_context(|| format!("drawing {}", path.display()))
}

fn draw_heatmap(
    path: &Path,
    title: &str,
    task_names: &[String],
    values: &[Vec<f64>],
    train_count: usize,
    text: bool,
) -> Result<()> {
    const CELL: (i32, i32) = (64, 30);
    const MARGIN: i32 = 12;
    const BAR_WIDTH: i32 = 16;
    let (rows, cols) = (values.len() as i32, values[0].len() as i32);
    let label_font = (FONT_FAMILY, 15).into_font();
    let title_font = (FONT_FAMILY, 20).into_font();
    // Without a font every text area collapses to nothing.
    let text_size =
        |font: &FontDesc, s: &str| if text { font.box_size(s).map(|(w, h)| (w as i32, h as i32)) } else { Ok((0, 0)) };
    let mut name_width = 0;
    for name in task_names {
        name_width = name_width.max(text_size(&label_font, name)?.0);
    }
    let (title_width, title_height) = text_size(&title_font, title)?;
    let gap = if text { 8 } else { 0 };
    let grid_x = MARGIN + name_width + gap;
    let grid_y = MARGIN + title_height + 2 * gap;
    let (grid_w, grid_h) = (cols * CELL.0, rows * CELL.1);
    let bar_x = grid_x + grid_w + 16;
    let bar_label_width = text_size(&label_font, "0.5")?.0 + gap;
    let width = (bar_x + BAR_WIDTH + bar_label_width + MARGIN).max(title_width + 2 * MARGIN);
    let height = grid_y + grid_h + text_size(&label_font, "y1")?.1 + 2 * gap + MARGIN;

    let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    for (r, row) in values.iter().enumerate() {
        let y0 = grid_y + r as i32 * CELL.1;
        for (c, &value) in row.iter().enumerate() {
            let x0 = grid_x + c as i32 * CELL.0;
            let colour = viridis(value);
            // One pixel less than the cell leaves a thin white grid between cells.
            root.draw(&Rectangle::new([(x0, y0), (x0 + CELL.0 - 1, y0 + CELL.1 - 1)], colour.filled()))?;
            if text {
                let style = label_font.color(&contrasting_text(colour)).pos(Pos::new(HPos::Center, VPos::Center));
                root.draw_text(&format!("{value:.2}"), &style, (x0 + CELL.0 / 2, y0 + CELL.1 / 2))?;
            }
        }
    }
    if train_count > 0 && train_count < values.len() {
        let y = grid_y + train_count as i32 * CELL.1;
        root.draw(&Rectangle::new([(MARGIN, y - 2), (grid_x + grid_w, y + 1)], BLACK.filled()))?;
    }
    // Colour bar: 1 at the top, 0 at the bottom, one row of pixels at a time (a filled
    // rectangle needs a height of at least one pixel to be drawn).
    for dy in 0..grid_h {
        let value = 1.0 - f64::from(dy) / f64::from(grid_h - 1).max(1.0);
        let y = grid_y + dy;
        root.draw(&Rectangle::new([(bar_x, y), (bar_x + BAR_WIDTH, y + 1)], viridis(value).filled()))?;
    }
    root.draw(&Rectangle::new([(bar_x, grid_y), (bar_x + BAR_WIDTH, grid_y + grid_h - 1)], BLACK.stroke_width(1)))?;

    if text {
        let centred = |h, v| label_font.color(&BLACK).pos(Pos::new(h, v));
        root.draw_text(title, &title_font.color(&BLACK).pos(Pos::new(HPos::Center, VPos::Top)), (width / 2, MARGIN))?;
        for (r, name) in task_names.iter().enumerate() {
            let y = grid_y + r as i32 * CELL.1 + CELL.1 / 2;
            root.draw_text(name, &centred(HPos::Right, VPos::Center), (grid_x - gap, y))?;
        }
        for c in 0..cols {
            let x = grid_x + c * CELL.0 + CELL.0 / 2;
            root.draw_text(&format!("y{}", c + 1), &centred(HPos::Center, VPos::Top), (x, grid_y + grid_h + gap))?;
        }
        for (value, y) in [(1.0, grid_y), (0.5, grid_y + grid_h / 2), (0.0, grid_y + grid_h - 1)] {
            root.draw_text(&format!("{value:.1}"), &centred(HPos::Left, VPos::Center), (bar_x + BAR_WIDTH + 4, y))?;
        }
    }
    root.present()?;
    Ok(())
}

/// The viridis colour map, linearly interpolated between nine samples of matplotlib's table:
/// perceptually uniform and readable in greyscale. Values are clamped to `[0, 1]`.
fn viridis(value: f64) -> RGBColor {
    const SAMPLES: [(u8, u8, u8); 9] = [
        (0x44, 0x01, 0x54),
        (0x47, 0x2d, 0x7b),
        (0x3b, 0x52, 0x8b),
        (0x2c, 0x72, 0x8e),
        (0x21, 0x91, 0x8c),
        (0x28, 0xae, 0x80),
        (0x5e, 0xc9, 0x62),
        (0xad, 0xdc, 0x30),
        (0xfd, 0xe7, 0x25),
    ];
    let t = value.clamp(0.0, 1.0) * (SAMPLES.len() - 1) as f64;
    let i = (t.floor() as usize).min(SAMPLES.len() - 2);
    let f = t - i as f64;
    let (a, b) = (SAMPLES[i], SAMPLES[i + 1]);
    let mix = |x: u8, y: u8| (f64::from(x) + f * (f64::from(y) - f64::from(x))).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Black on light cells, white on dark ones, by perceived luminance.
fn contrasting_text(background: RGBColor) -> RGBColor {
    let RGBColor(r, g, b) = background;
    let luminance = 0.299 * f64::from(r) + 0.587 * f64::from(g) + 0.114 * f64::from(b);
    if luminance > 140.0 {
        BLACK
    } else {
        WHITE
    }
}

/// Draws one line per `(name, points)` series, points being `(x, y)`, with a legend, as a PNG.
pub fn learning_curves(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    let curves: Vec<Curve> = series
        .iter()
        .map(|(name, points)| Curve { name, points: points.iter().map(|&(x, y)| (x, y, y, y)).collect(), band: false })
        .collect();
    plot_curves(path, title, x_label, y_label, &curves)
}

/// A point of a curve with a band: `(x, mean, lo, hi)`.
pub type BandPoint = (f64, f64, f64, f64);

/// Like [`learning_curves`], with [`BandPoint`]s `(x, mean, lo, hi)`: a line through the means over a
/// translucent band from `lo` to `hi` (a confidence interval, or min to max over seeds).
pub fn learning_curves_with_bands(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<BandPoint>)],
) -> Result<()> {
    let curves: Vec<Curve> =
        series.iter().map(|(name, points)| Curve { name, points: points.clone(), band: true }).collect();
    plot_curves(path, title, x_label, y_label, &curves)
}

struct Curve<'a> {
    name: &'a str,
    points: Vec<BandPoint>,
    band: bool,
}

fn plot_curves(path: &Path, title: &str, x_label: &str, y_label: &str, curves: &[Curve]) -> Result<()> {
    ensure!(!curves.is_empty(), "learning curves: no series");
    for curve in curves {
        let name = curve.name;
        ensure!(!curve.points.is_empty(), "learning curves: series {name:?} has no points");
        for &(x, mean, lo, hi) in &curve.points {
            ensure!(
                [x, mean, lo, hi].iter().all(|v| v.is_finite()),
                "learning curves: series {name:?} has a non-finite value at x = {x}"
            );
            ensure!(lo <= hi, "learning curves: series {name:?} has lo {lo} > hi {hi} at x = {x}");
        }
    }
    draw_curves(path, [title, x_label, y_label], curves, text_available())
        .with_context(|| format!("drawing {}", path.display()))
}

/// Distinguishable line colours (matplotlib's "tab10").
const PALETTE: [RGBColor; 10] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0x7f, 0x7f, 0x7f),
    RGBColor(0xbc, 0xbd, 0x22),
    RGBColor(0x17, 0xbe, 0xcf),
];

fn draw_curves(path: &Path, [title, x_label, y_label]: [&str; 3], curves: &[Curve], text: bool) -> Result<()> {
    let points = || curves.iter().flat_map(|c| c.points.iter());
    let x_range = padded(points().map(|p| p.0), 0.0);
    let y_range = padded(points().flat_map(|p| [p.1, p.2, p.3]), 0.05);

    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(16);
    if text {
        builder.caption(title, (FONT_FAMILY, 22)).x_label_area_size(48).y_label_area_size(72);
    }
    let mut chart = builder.build_cartesian_2d(x_range, y_range)?;
    let mut mesh = chart.configure_mesh();
    mesh.light_line_style(BLACK.mix(0.05)).bold_line_style(BLACK.mix(0.15));
    if text {
        mesh.x_desc(x_label)
            .y_desc(y_label)
            .x_label_formatter(&tick_label)
            .y_label_formatter(&tick_label)
            .label_style((FONT_FAMILY, 14))
            .axis_desc_style((FONT_FAMILY, 16));
    }
    mesh.draw()?;

    let colour = |i: usize| PALETTE[i % PALETTE.len()];
    // Bands first, so that no band hides another series' line.
    for (i, curve) in curves.iter().enumerate().filter(|(_, c)| c.band) {
        let upper = curve.points.iter().map(|p| (p.0, p.3));
        let lower = curve.points.iter().rev().map(|p| (p.0, p.2));
        chart.draw_series(std::iter::once(Polygon::new(upper.chain(lower).collect::<Vec<_>>(), colour(i).mix(0.2))))?;
    }
    for (i, curve) in curves.iter().enumerate() {
        let style = colour(i).stroke_width(2);
        let line: Vec<(f64, f64)> = curve.points.iter().map(|p| (p.0, p.1)).collect();
        // A lone point makes no line; a dot keeps it visible.
        let dot = (line.len() == 1).then(|| Circle::new(line[0], 4, style.filled()));
        chart.draw_series(dot)?;
        let legend = chart.draw_series(std::iter::once(PathElement::new(line, style)))?;
        legend.label(curve.name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FONT_FAMILY, 14))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// The range spanned by `values`, widened by `pad` of its width on each side; a range of a
/// single value is widened to a unit around it so the plot still has an axis.
fn padded(values: impl Iterator<Item = f64>, pad: f64) -> Range<f64> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let span = hi - lo;
    if span > 0.0 {
        lo - pad * span..hi + pad * span
    } else {
        let half = 0.5 * lo.abs().max(1.0);
        lo - half..hi + half
    }
}

/// Axis tick text: frame counts in the millions read better as `2.5M` than as `2500000`.
fn tick_label(v: &f64) -> String {
    let a = v.abs();
    let trimmed =
        |x: f64, suffix: &str| format!("{}{suffix}", format!("{x:.4}").trim_end_matches('0').trim_end_matches('.'));
    if a >= 1e9 {
        trimmed(v / 1e9, "G")
    } else if a >= 1e6 {
        trimmed(v / 1e6, "M")
    } else if a >= 1e4 {
        trimmed(v / 1e3, "k")
    } else if a > 0.0 && a < 1e-3 {
        format!("{v:.1e}")
    } else {
        trimmed(*v, "")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checks the PNG signature and the IHDR image size, and that the file is not a stub.
    fn assert_png(path: &Path, min_size: (u32, u32)) {
        let bytes = std::fs::read(path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
        assert_eq!(&bytes[12..16], b"IHDR");
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let height = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert!(width >= min_size.0 && height >= min_size.1, "{width}x{height} is too small");
        assert!(bytes.len() > 1000, "{} has only {} bytes", path.display(), bytes.len());
    }

    fn tasks() -> (Vec<String>, Vec<Vec<f64>>) {
        let names = ["reach", "push", "pick-place", "door-open", "drawer-close"].map(String::from).to_vec();
        let values = (0..names.len())
            .map(|t| {
                let raw: Vec<f64> = (0..4).map(|k| 1.0 + ((t * 4 + k) % 7) as f64).collect();
                let sum: f64 = raw.iter().sum();
                raw.iter().map(|v| v / sum).collect()
            })
            .collect();
        (names, values)
    }

    #[test]
    fn heatmap_writes_png() {
        let dir = tempfile::tempdir().unwrap();
        let (names, values) = tasks();
        let path = dir.path().join("composition.png");
        composition_heatmap(&path, "Subtask composition (ML10)", &names, &values, 3).unwrap();
        assert_png(&path, (4 * 64, 5 * 30));
        for train_count in [0, names.len()] {
            composition_heatmap(&path, "all one group", &names, &values, train_count).unwrap();
            assert_png(&path, (4 * 64, 5 * 30));
        }
    }

    #[test]
    fn heatmap_without_font_still_draws() {
        let dir = tempfile::tempdir().unwrap();
        let (names, values) = tasks();
        let path = dir.path().join("composition.png");
        draw_heatmap(&path, "title", &names, &values, 3, false).unwrap();
        assert_png(&path, (4 * 64, 5 * 30));
    }

    #[test]
    fn heatmap_rejects_bad_input() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        let (names, values) = tasks();
        let mut ragged = values.clone();
        ragged[2].pop();
        let mut nan = values.clone();
        nan[1][0] = f64::NAN;
        assert!(composition_heatmap(&path, "t", &names, &ragged, 3).is_err());
        assert!(composition_heatmap(&path, "t", &names, &nan, 3).is_err());
        assert!(composition_heatmap(&path, "t", &names[..4], &values, 3).is_err());
        assert!(composition_heatmap(&path, "t", &names, &values, 6).is_err());
        assert!(composition_heatmap(&path, "t", &[], &[], 0).is_err());
        assert!(composition_heatmap(&path, "t", &names[..1], &[vec![]], 0).is_err());
        assert!(!path.exists());
    }

    fn curve(offset: f64) -> Vec<(f64, f64)> {
        (0..50).map(|i| (i as f64 * 2e5, offset + (i as f64 / 10.0).tanh())).collect()
    }

    #[test]
    fn learning_curves_write_png() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.png");
        let series = vec![("SDVT".to_owned(), curve(0.0)), ("VariBAD".to_owned(), curve(-0.3))];
        learning_curves(&path, "ML10 success", "frames", "success rate", &series).unwrap();
        assert_png(&path, (900, 560));

        let banded: Vec<(String, Vec<BandPoint>)> = series
            .iter()
            .map(|(name, pts)| (name.clone(), pts.iter().map(|&(x, y)| (x, y, y - 0.1, y + 0.1)).collect()))
            .collect();
        learning_curves_with_bands(&path, "ML10 success", "frames", "success rate", &banded).unwrap();
        assert_png(&path, (900, 560));

        // Degenerate but valid: a single point, a constant series.
        let single = vec![("one".to_owned(), vec![(3.0, 0.5)]), ("flat".to_owned(), vec![(3.0, 0.5), (3.0, 0.5)])];
        learning_curves(&path, "t", "x", "y", &single).unwrap();
        assert_png(&path, (900, 560));
    }

    #[test]
    fn learning_curves_without_font_still_draw() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.png");
        let curves = [Curve { name: "a", points: vec![(0.0, 1.0, 0.5, 1.5), (1.0, 2.0, 1.0, 3.0)], band: true }];
        draw_curves(&path, ["t", "x", "y"], &curves, false).unwrap();
        assert_png(&path, (900, 560));
    }

    #[test]
    fn learning_curves_reject_bad_input() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        assert!(learning_curves(&path, "t", "x", "y", &[]).is_err());
        assert!(learning_curves(&path, "t", "x", "y", &[("empty".to_owned(), vec![])]).is_err());
        assert!(learning_curves(&path, "t", "x", "y", &[("nan".to_owned(), vec![(0.0, f64::NAN)])]).is_err());
        let inverted = [("inverted".to_owned(), vec![(0.0, 1.0, 2.0, 0.0)])];
        assert!(learning_curves_with_bands(&path, "t", "x", "y", &inverted).is_err());
        assert!(!path.exists());
    }

    #[test]
    fn unwritable_path_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("missing-dir").join("curves.png");
        assert!(learning_curves(&path, "t", "x", "y", &[("a".to_owned(), curve(0.0))]).is_err());
        let (names, values) = tasks();
        assert!(composition_heatmap(&path, "t", &names, &values, 3).is_err());
    }

    #[test]
    fn colour_map_ends_and_contrast() {
        assert_eq!(viridis(0.0), RGBColor(0x44, 0x01, 0x54));
        assert_eq!(viridis(1.0), RGBColor(0xfd, 0xe7, 0x25));
        assert_eq!(viridis(2.0), viridis(1.0));
        assert_eq!(contrasting_text(viridis(0.0)), WHITE);
        assert_eq!(contrasting_text(viridis(1.0)), BLACK);
    }

    #[test]
    fn tick_labels_are_compact() {
        assert_eq!(tick_label(&2.5e6), "2.5M");
        assert_eq!(tick_label(&20_000.0), "20k");
        assert_eq!(tick_label(&0.25), "0.25");
        assert_eq!(tick_label(&-1.0), "-1");
        assert_eq!(tick_label(&0.0), "0");
        assert_eq!(tick_label(&100.0), "100");
        assert_eq!(tick_label(&2e-4), "2.0e-4");
    }
}
