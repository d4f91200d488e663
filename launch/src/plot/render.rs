//! A small figure model (rows of panels, each with lines in drawing coordinates) and its
//! rendering with plotters to PNG (drawn at twice the size and averaged down, so lines and
//! text are anti-aliased) and SVG. Ticks are computed here, not by plotters, so a log axis gets
//! decade ticks labelled 10ⁿ and a linear axis numbers with just the digits its step needs.

use super::decimate::{Pts, m4};
use super::text::{FAMILY, Fonted, text_size};
use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// How an axis maps values: drawing coordinates are the value, its log10, or −log10 (so that
/// "time to go" T − t decreases to the right).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    Linear,
    Log,
    NegLog,
}

#[derive(Debug, Clone)]
pub struct Axis {
    pub scale: Scale,
    /// In drawing coordinates.
    pub range: (f64, f64),
    pub desc: String,
    /// Names of the positions 0, 1, 2, … of a categorical axis (swept values that are not
    /// numbers, or a heat map's cells): ticked and labelled at each position. Empty for a
    /// numeric axis.
    pub labels: Vec<String>,
}

#[derive(Debug, Clone)]
pub struct Line {
    pub label: Option<String>,
    pub color: RGBColor,
    /// Stroke width in pixels of the 1× figure.
    pub width: f64,
    pub dashed: bool,
    /// Connected runs, in drawing coordinates.
    pub segs: Vec<Pts>,
}

#[derive(Debug, Clone)]
pub struct Panel {
    pub caption: Option<String>,
    pub x: Axis,
    pub y: Axis,
    pub lines: Vec<Line>,
    pub legend: bool,
    /// Small text lines under the panel (the row grows to make room).
    pub notes: Vec<String>,
}

pub struct Row {
    pub height: u32,
    pub panels: Vec<Panel>,
}

pub struct Figure {
    pub title: String,
    pub subtitle: Vec<String>,
    pub width: u32,
    pub rows: Vec<Row>,
}

const TITLE_EM: f64 = 19.0;
const SUBTITLE_EM: f64 = 13.5;
const DESC_EM: f64 = 15.0;
const TICK_EM: f64 = 13.0;
const LEGEND_EM: f64 = 13.0;
const NOTE_EM: f64 = 12.5;
/// Supersampling factor of the PNG.
const SS: u32 = 2;

impl Figure {
    fn header_height(&self) -> u32 {
        (14.0 + TITLE_EM * 1.35 + self.subtitle.len() as f64 * SUBTITLE_EM * 1.4 + 6.0).round()
            as u32
    }

    pub fn height(&self) -> u32 {
        self.header_height() + self.rows.iter().map(Row::full_height).sum::<u32>() + 10
    }
}

impl Row {
    fn full_height(&self) -> u32 {
        let notes = self.panels.iter().map(|p| p.notes.len()).max().unwrap_or(0);
        self.height + (NOTE_EM * 1.4 * notes as f64).round() as u32
    }
}

fn px(s: f64, v: f64) -> i32 {
    (v * s).round() as i32
}

fn stroke(s: f64, w: f64) -> u32 {
    ((w * s).round() as u32).max(1)
}

fn font(s: f64, em: f64) -> TextStyle<'static> {
    // plotters sizes are 1.24 × em (see text.rs).
    TextStyle::from((FAMILY, em * 1.24 * s)).color(&RGBColor(20, 20, 20))
}

/// Tick positions (labelled, minor) for an axis, and the decimals of a linear label.
struct Ticks {
    bold: Vec<f64>,
    light: Vec<f64>,
    decimals: usize,
    sci: Option<i32>,
}

/// The smallest of 1, 2, 2.5, 5 × 10ᵏ at or above `v` (> 0).
pub fn nice_ceil(v: f64) -> f64 {
    let mag = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|f| f * mag)
        .find(|&c| c >= v * (1.0 - 1e-12))
        .unwrap_or(10.0 * mag)
}

fn nice_step(span: f64, target: usize) -> f64 {
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let f = if norm <= 1.0 {
        1.0
    } else if norm <= 2.0 {
        2.0
    } else if norm <= 2.5 {
        2.5
    } else if norm <= 5.0 {
        5.0
    } else {
        10.0
    };
    f * mag
}

fn ticks(a: &Axis, target: usize) -> Ticks {
    let (lo, hi) = a.range;
    if !a.labels.is_empty() {
        return Ticks {
            bold: (0..a.labels.len()).map(|i| i as f64).collect(),
            light: Vec::new(),
            decimals: 0,
            sci: None,
        };
    }
    match a.scale {
        Scale::Linear => {
            let step = nice_step(hi - lo, target);
            let first = (lo / step).ceil() as i64;
            let last = (hi / step).floor() as i64;
            let bold: Vec<f64> = (first..=last).map(|k| k as f64 * step).collect();
            let half = step / 2.0;
            let lf = (lo / half).ceil() as i64;
            let ll = (hi / half).floor() as i64;
            let light = (lf..=ll)
                .map(|k| k as f64 * half)
                .filter(|v| bold.iter().all(|b| (b - v).abs() > half * 1e-6))
                .collect();
            let mag = hi.abs().max(lo.abs());
            let sci = if mag >= 1e5 || (mag < 1e-3 && mag > 0.0) {
                Some(mag.log10().floor() as i32)
            } else {
                None
            };
            let eff = match sci {
                Some(e) => step / 10f64.powi(e),
                None => step,
            };
            let mut decimals = (-eff.log10().floor()).max(0.0) as usize;
            if ((eff / 10f64.powi(-(decimals as i32)))
                - (eff / 10f64.powi(-(decimals as i32))).round())
            .abs()
                > 1e-6
            {
                decimals += 1;
            }
            Ticks {
                bold,
                light,
                decimals,
                sci,
            }
        }
        Scale::Log | Scale::NegLog => {
            let (first, last) = (lo.ceil() as i64, hi.floor() as i64);
            let decades = (last - first).max(0) as usize;
            let every = if decades <= 10 {
                1
            } else {
                decades.div_ceil(10) as i64
            };
            let bold: Vec<f64> = (first..=last)
                .filter(|k| k.rem_euclid(every) == 0)
                .map(|k| k as f64)
                .collect();
            let mut light = Vec::new();
            if decades <= 6 {
                for k in (lo.floor() as i64)..=(hi.ceil() as i64) {
                    for m in 2..=9 {
                        let v = k as f64 + (m as f64).log10();
                        let v = if a.scale == Scale::NegLog {
                            k as f64 - (m as f64).log10() + 1.0
                        } else {
                            v
                        };
                        if v > lo && v < hi {
                            light.push(v);
                        }
                    }
                }
            } else {
                light = (first..=last)
                    .filter(|k| k.rem_euclid(every) != 0)
                    .map(|k| k as f64)
                    .collect();
            }
            Ticks {
                bold,
                light,
                decimals: 0,
                sci: None,
            }
        }
    }
}

const SUPERSCRIPT: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
const SUBSCRIPT: [char; 10] = ['₀', '₁', '₂', '₃', '₄', '₅', '₆', '₇', '₈', '₉'];

pub fn superscript(k: i64) -> String {
    let mut s = String::new();
    if k < 0 {
        s.push('⁻');
    }
    for c in k.unsigned_abs().to_string().chars() {
        s.push(SUPERSCRIPT[c as usize - '0' as usize]);
    }
    s
}

pub fn subscript(k: usize) -> String {
    k.to_string()
        .chars()
        .map(|c| SUBSCRIPT[c as usize - '0' as usize])
        .collect()
}

/// "10⁻¹¹"
pub fn pow10(k: i64) -> String {
    format!("10{}", superscript(k))
}

/// A number for a person: `1.98×10⁻¹¹`, `0.0092`, `76.4`, with a real minus sign.
pub fn human(v: f64, digits: usize) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    let s = if !(1e-3..1e5).contains(&a) {
        let e = a.log10().floor() as i32;
        let mut mant = v / 10f64.powi(e);
        let mut e = e;
        if format!("{:.*}", digits, mant.abs()).starts_with("10") {
            mant /= 10.0;
            e += 1;
        }
        format!("{:.*}×{}", digits, mant, pow10(e as i64))
    } else {
        let sig = digits as i32 + 1;
        let dec = (sig - 1 - a.log10().floor() as i32).max(0) as usize;
        format!("{v:.dec$}")
    };
    s.replace('-', "−")
}

fn label_linear(v: f64, t: &Ticks) -> String {
    // A common power of ten goes into the axis description (see `desc`).
    let v = match t.sci {
        Some(e) => v / 10f64.powi(e),
        None => v,
    };
    let s = format!("{:.*}", t.decimals, v);
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        return "0".into();
    }
    s.replace('-', "−")
}

/// The axis description, with the power of ten the linear tick labels leave out.
fn desc(a: &Axis, t: &Ticks) -> String {
    match t.sci {
        Some(e) => format!("{}, ×{}", a.desc, pow10(i64::from(e))),
        None => a.desc.clone(),
    }
}

fn label(v: f64, a: &Axis, t: &Ticks) -> String {
    if !a.labels.is_empty() {
        let i = v.round();
        return match a.labels.get(i as usize) {
            Some(name) if (v - i).abs() < 1e-9 && i >= 0.0 => name.clone(),
            _ => String::new(),
        };
    }
    match a.scale {
        Scale::Linear => label_linear(v, t),
        Scale::Log | Scale::NegLog => {
            if (v - v.round()).abs() > 1e-9 || !t.bold.iter().any(|b| (b - v).abs() < 1e-9) {
                return String::new();
            }
            let k = v.round() as i64;
            pow10(if a.scale == Scale::Log { k } else { -k })
        }
    }
}

/// A linear f64 axis with the ticks given (plotters' own f64 axis picks its own ticks).
struct Ticked {
    lo: f64,
    hi: f64,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        if self.hi == self.lo {
            return (limit.1 - limit.0) / 2;
        }
        let f = (v - self.lo) / (self.hi - self.lo);
        let len = f64::from(limit.1 - limit.0);
        if !f.is_finite() {
            return if f > 0.0 { limit.1 } else { limit.0 };
        }
        // Far outside the panel: keep the pixel in i32 (it is clipped anyway).
        let p = (len * f).clamp(-1e6, 1e6);
        if len >= 0.0 {
            limit.0 + (p + 1e-3).floor() as i32
        } else {
            limit.0 + (p - 1e-3).ceil() as i32
        }
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Cells of 8×8 pixels that the panel's lines pass through, to place boxes where they hide
/// the least.
struct Occupancy {
    x0: i32,
    y0: i32,
    cols: i32,
    rows: i32,
    cell: i32,
    hit: Vec<u32>,
}

impl Occupancy {
    fn new(xr: &std::ops::Range<i32>, yr: &std::ops::Range<i32>, cell: i32) -> Self {
        let cols = ((xr.end - xr.start) / cell + 1).max(1);
        let rows = ((yr.end - yr.start) / cell + 1).max(1);
        Self {
            x0: xr.start,
            y0: yr.start,
            cols,
            rows,
            cell,
            hit: vec![0; (cols * rows) as usize],
        }
    }

    fn mark(&mut self, (x, y): (i32, i32), w: u32) {
        let (c, r) = ((x - self.x0) / self.cell, (y - self.y0) / self.cell);
        if x >= self.x0 && y >= self.y0 && c < self.cols && r < self.rows {
            let i = (r * self.cols + c) as usize;
            self.hit[i] = self.hit[i].saturating_add(w);
        }
    }

    fn line(&mut self, a: (i32, i32), b: (i32, i32), w: u32) {
        let d = (b.0 - a.0).abs().max((b.1 - a.1).abs());
        let n = (d / (self.cell / 2).max(1)).clamp(1, 4096);
        for k in 0..=n {
            let f = f64::from(k) / f64::from(n);
            let p = (
                a.0 + (f64::from(b.0 - a.0) * f).round() as i32,
                a.1 + (f64::from(b.1 - a.1) * f).round() as i32,
            );
            self.mark(p, w);
        }
    }

    fn cost(&self, r: &[(i32, i32); 2]) -> u64 {
        let c0 = ((r[0].0 - self.x0) / self.cell).clamp(0, self.cols - 1);
        let c1 = ((r[1].0 - self.x0) / self.cell).clamp(0, self.cols - 1);
        let r0 = ((r[0].1 - self.y0) / self.cell).clamp(0, self.rows - 1);
        let r1 = ((r[1].1 - self.y0) / self.cell).clamp(0, self.rows - 1);
        let mut sum = 0u64;
        for row in r0..=r1 {
            for col in c0..=c1 {
                sum += u64::from(self.hit[(row * self.cols + col) as usize]);
            }
        }
        sum
    }

    fn block(&mut self, r: &[(i32, i32); 2]) {
        let mut y = r[0].1;
        while y <= r[1].1 {
            let mut x = r[0].0;
            while x <= r[1].0 {
                self.mark((x, y), 1_000_000);
                x += self.cell;
            }
            y += self.cell;
        }
    }
}

/// Where a box of `size` goes in the plotting area: the corner (or edge middle) where it hides
/// the least, the upper right first on ties.
fn place(
    occ: &Occupancy,
    xr: &std::ops::Range<i32>,
    yr: &std::ops::Range<i32>,
    (w, h): (i32, i32),
    m: i32,
) -> [(i32, i32); 2] {
    let left = xr.start + m;
    let right = xr.end - m - w;
    let mid = (xr.start + xr.end - w) / 2;
    let top = yr.start + m;
    let bottom = yr.end - m - h;
    let candidates = [
        (right, top),
        (left, top),
        (right, bottom),
        (left, bottom),
        (mid, top),
        (mid, bottom),
    ];
    let mut best: Option<(u64, [(i32, i32); 2])> = None;
    for (x, y) in candidates {
        let r = [(x, y), (x + w, y + h)];
        let c = occ.cost(&r);
        if best.is_none_or(|(bc, _)| c < bc) {
            best = Some((c, r));
        }
    }
    best.map_or([(left, top), (left + w, top + h)], |(_, r)| r)
}

fn draw_panel<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    area: &DrawingArea<DB, Shift>,
    p: &Panel,
    s: f64,
) -> DrawResult<DB> {
    let (aw, _) = area.dim_in_pixel();
    let xt = ticks(
        &p.x,
        ((f64::from(aw) / s) / 110.0).round().max(3.0) as usize,
    );
    let yt = ticks(&p.y, 6);
    let xr = Ticked {
        lo: p.x.range.0,
        hi: p.x.range.1,
        bold: xt.bold.clone(),
        light: xt.light.clone(),
    };
    let yr = Ticked {
        lo: p.y.range.0,
        hi: p.y.range.1,
        bold: yt.bold.clone(),
        light: yt.light.clone(),
    };
    let (_, ah) = area.dim_in_pixel();
    let notes_h = px(s, NOTE_EM * 1.4 * p.notes.len() as f64);
    let (area, _) = area.split_vertically(ah as i32 - notes_h);
    let mut b = ChartBuilder::on(&area);
    b.margin_top(px(s, 10.0))
        .margin_right(px(s, 22.0))
        .margin_left(px(s, 8.0))
        .margin_bottom(px(s, 4.0))
        .x_label_area_size(px(s, 50.0))
        .y_label_area_size(px(s, 92.0));
    if let Some(c) = &p.caption {
        b.caption(c, font(s, DESC_EM));
    }
    let mut chart = b.build_cartesian_2d(xr, yr)?;
    let xf = |v: &f64| label(*v, &p.x, &xt);
    let yf = |v: &f64| label(*v, &p.y, &yt);
    chart
        .configure_mesh()
        .x_desc(desc(&p.x, &xt))
        .y_desc(desc(&p.y, &yt))
        .x_label_formatter(&xf)
        .y_label_formatter(&yf)
        .label_style(font(s, TICK_EM))
        .axis_desc_style(font(s, DESC_EM))
        .bold_line_style(RGBColor(218, 218, 218).stroke_width(stroke(s, 1.0)))
        .light_line_style(RGBColor(240, 240, 240).stroke_width(stroke(s, 1.0)))
        .axis_style(RGBColor(60, 60, 60).stroke_width(stroke(s, 1.0)))
        .set_all_tick_mark_size(px(s, 5.0))
        .draw()?;

    let (x0, x1) = p.x.range;
    let (y0, y1) = p.y.range;
    let (pxr, pyr) = chart.plotting_area().get_pixel_range();
    let columns = (pxr.end - pxr.start).max(1) as usize;
    let mut occ = Occupancy::new(&pxr, &pyr, px(s, 8.0).max(2));
    // Dashed markers (T, reference slopes) first: data is drawn over them, so a fall at T
    // stays visible on the marker.
    let order = p
        .lines
        .iter()
        .filter(|l| l.dashed)
        .chain(p.lines.iter().filter(|l| !l.dashed));
    for line in order {
        let style = line.color.stroke_width(stroke(s, line.width));
        for seg in &line.segs {
            if seg.len() == 1 {
                occ.mark(chart.backend_coord(&seg[0]), 1);
                chart.draw_series(std::iter::once(Circle::new(
                    seg[0],
                    stroke(s, line.width),
                    line.color.filled(),
                )))?;
                continue;
            }
            let pts = if line.dashed {
                seg.clone()
            } else {
                m4(seg, x0, x1, columns)
            };
            for w in pts.windows(2) {
                occ.line(chart.backend_coord(&w[0]), chart.backend_coord(&w[1]), 1);
            }
            if line.dashed {
                chart.draw_series(DashedLineSeries::new(pts, px(s, 7.0), px(s, 4.0), style))?;
            } else {
                chart.draw_series(LineSeries::new(pts, style))?;
            }
        }
    }
    // Full frame.
    chart.plotting_area().draw(&Rectangle::new(
        [(x0, y0), (x1, y1)],
        RGBColor(60, 60, 60).stroke_width(stroke(s, 1.0)),
    ))?;

    let margin = px(s, 8.0);
    let entries: Vec<&Line> = p.lines.iter().filter(|l| l.label.is_some()).collect();
    if p.legend && !entries.is_empty() {
        let em = LEGEND_EM * s;
        let line_h = (em * 1.45).round() as i32;
        let sample = px(s, 28.0);
        let pad = px(s, 9.0);
        let text_w = entries
            .iter()
            .map(|l| text_size(l.label.as_deref().unwrap_or(""), em * 1.24).0 as i32)
            .max()
            .unwrap_or(0);
        let n = entries.len() as i32;
        let size = (
            pad * 2 + sample + px(s, 8.0) + text_w,
            pad * 2 + line_h * n - (line_h - em.round() as i32),
        );
        let r = place(&occ, &pxr, &pyr, size, margin);
        occ.block(&r);
        root.draw(&Rectangle::new(r, WHITE.mix(0.9).filled()))?;
        root.draw(&Rectangle::new(
            r,
            RGBColor(170, 170, 170).stroke_width(stroke(s, 1.0)),
        ))?;
        for (i, l) in entries.iter().enumerate() {
            let cy = r[0].1 + pad + (em / 2.0).round() as i32 + i as i32 * line_h;
            let x = r[0].0 + pad;
            let style = l.color.stroke_width(stroke(s, l.width.max(1.5)));
            if l.dashed {
                root.draw(&PathElement::new(
                    vec![(x, cy), (x + sample * 2 / 5, cy)],
                    style,
                ))?;
                root.draw(&PathElement::new(
                    vec![(x + sample * 3 / 5, cy), (x + sample, cy)],
                    style,
                ))?;
            } else {
                root.draw(&PathElement::new(vec![(x, cy), (x + sample, cy)], style))?;
            }
            root.draw(&Text::new(
                l.label.as_deref().unwrap_or(""),
                (x + sample + px(s, 8.0), cy),
                font(s, LEGEND_EM).pos(Pos::new(HPos::Left, VPos::Center)),
            ))?;
        }
    }
    // Notes: small lines under the axis description, never over the data.
    for (i, note) in p.notes.iter().enumerate() {
        let y = pyr.end + px(s, 54.0 + NOTE_EM * 1.4 * i as f64);
        root.draw(&Text::new(
            note.as_str(),
            (pxr.start, y),
            font(s, NOTE_EM)
                .color(&RGBColor(80, 80, 80))
                .pos(Pos::new(HPos::Left, VPos::Top)),
        ))?;
    }
    Ok(())
}

fn draw_figure<DB: DrawingBackend>(
    fig: &Figure,
    root: &DrawingArea<DB, Shift>,
    s: f64,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let (w, _) = root.dim_in_pixel();
    let cx = (w / 2) as i32;
    let mut y = px(s, 12.0);
    root.draw(&Text::new(
        fig.title.as_str(),
        (cx, y),
        font(s, TITLE_EM).pos(Pos::new(HPos::Center, VPos::Top)),
    ))?;
    y += px(s, TITLE_EM * 1.35);
    for sub in &fig.subtitle {
        root.draw(&Text::new(
            sub.as_str(),
            (cx, y),
            font(s, SUBTITLE_EM)
                .color(&RGBColor(70, 70, 70))
                .pos(Pos::new(HPos::Center, VPos::Top)),
        ))?;
        y += px(s, SUBTITLE_EM * 1.4);
    }
    let (_, mut rest) = root.split_vertically(px(s, f64::from(fig.header_height())));
    for row in &fig.rows {
        let (this, below) = rest.split_vertically(px(s, f64::from(row.full_height())));
        rest = below;
        let cells = this.split_evenly((1, row.panels.len().max(1)));
        for (cell, panel) in cells.iter().zip(&row.panels) {
            draw_panel(root, cell, panel, s)?;
        }
    }
    Ok(())
}

/// The figure as PNG bytes (RGB, 150 dpi).
pub fn png(fig: &Figure) -> Result<Vec<u8>> {
    let (w, h) = (fig.width, fig.height());
    let (bw, bh) = (w * SS, h * SS);
    let mut buf = vec![255u8; (bw * bh * 3) as usize];
    {
        let backend = Fonted {
            inner: BitMapBackend::with_buffer(&mut buf, (bw, bh)),
            raster: true,
        };
        let root = backend.into_drawing_area();
        draw_figure(fig, &root, f64::from(SS)).map_err(|e| anyhow!("drawing: {e}"))?;
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    // Box filter SS×SS → 1.
    let (w_us, ss) = (w as usize, SS as usize);
    let row_in = bw as usize * 3;
    let n = (ss * ss) as u32;
    let mut out = vec![0u8; w_us * h as usize * 3];
    let mut acc = vec![0u32; w_us * 3];
    for (y, dst) in out.chunks_exact_mut(w_us * 3).enumerate() {
        acc.iter_mut().for_each(|a| *a = 0);
        for dy in 0..ss {
            let src = &buf[(y * ss + dy) * row_in..(y * ss + dy + 1) * row_in];
            for (x, px) in src.chunks_exact(3 * ss).enumerate() {
                let a = &mut acc[x * 3..x * 3 + 3];
                for sub in px.chunks_exact(3) {
                    a[0] += u32::from(sub[0]);
                    a[1] += u32::from(sub[1]);
                    a[2] += u32::from(sub[2]);
                }
            }
        }
        for (d, a) in dst.iter_mut().zip(&acc) {
            *d = ((a + n / 2) / n) as u8;
        }
    }
    let mut bytes = Vec::with_capacity(out.len() / 8);
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        enc.set_pixel_dims(Some(png::PixelDimensions {
            xppu: 5906,
            yppu: 5906,
            unit: png::Unit::Meter,
        }));
        let mut wr = enc.write_header()?;
        wr.write_image_data(&out)?;
        wr.finish()?;
    }
    Ok(bytes)
}

/// plotters writes `font-size="13.499999999999998"` (size / 1.24 in floating point): round
/// those to two decimals.
fn tidy_font_sizes(svg: &str) -> String {
    const KEY: &str = "font-size=\"";
    let mut out = String::with_capacity(svg.len());
    let mut rest = svg;
    while let Some(i) = rest.find(KEY) {
        let (head, tail) = rest.split_at(i + KEY.len());
        out.push_str(head);
        let end = tail.find('"').unwrap_or(0);
        match tail[..end].parse::<f64>() {
            Ok(v) => {
                let r = format!("{v:.2}");
                out.push_str(r.trim_end_matches('0').trim_end_matches('.'));
            }
            Err(_) => out.push_str(&tail[..end]),
        }
        rest = &tail[end..];
    }
    out.push_str(rest);
    out
}

/// The figure as an SVG document.
pub fn svg(fig: &Figure) -> Result<String> {
    let mut s = String::new();
    {
        let backend = Fonted {
            inner: SVGBackend::with_string(&mut s, (fig.width, fig.height())),
            raster: false,
        };
        let root = backend.into_drawing_area();
        draw_figure(fig, &root, 1.0).map_err(|e| anyhow!("drawing: {e}"))?;
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    Ok(tidy_font_sizes(&s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_for_people() {
        assert_eq!(human(1.9760193481488386e-11, 2), "1.98×10⁻¹¹");
        assert_eq!(human(-0.0092, 2), "−0.00920");
        assert_eq!(human(76.4, 2), "76.4");
        assert_eq!(human(9.999e-4, 2), "1.00×10⁻³");
        assert_eq!(pow10(-11), "10⁻¹¹");
        assert_eq!(subscript(12), "₁₂");
    }

    /// A categorical axis is ticked at every position and labelled with its names only there.
    #[test]
    fn a_categorical_axis_names_its_positions() {
        let a = Axis {
            labels: vec!["rk4".into(), "euler".into(), "1e-3".into()],
            scale: Scale::Linear,
            range: (-0.5, 2.5),
            desc: String::new(),
        };
        let t = ticks(&a, 10);
        assert_eq!(t.bold, vec![0.0, 1.0, 2.0]);
        assert!(t.light.is_empty());
        let names: Vec<String> = t.bold.iter().map(|v| label(*v, &a, &t)).collect();
        assert_eq!(names, ["rk4", "euler", "1e-3"]);
        assert_eq!(label(0.5, &a, &t), "");
        assert_eq!(label(3.0, &a, &t), "");
    }

    #[test]
    fn linear_ticks_are_round_numbers() {
        let a = Axis {
            labels: Vec::new(),
            scale: Scale::Linear,
            range: (0.0, 10.0),
            desc: String::new(),
        };
        let t = ticks(&a, 10);
        assert_eq!(t.bold, (0..=10).map(f64::from).collect::<Vec<_>>());
        assert_eq!(label(3.0, &a, &t), "3");
        let a = Axis {
            labels: Vec::new(),
            scale: Scale::Linear,
            range: (-0.013, 0.021),
            desc: String::new(),
        };
        let t = ticks(&a, 6);
        let labels: Vec<String> = t.bold.iter().map(|v| label(*v, &a, &t)).collect();
        assert!(labels.contains(&"0".to_string()), "{labels:?}");
        assert!(labels.contains(&"−0.01".to_string()), "{labels:?}");
    }

    #[test]
    fn log_ticks_are_decades() {
        let a = Axis {
            labels: Vec::new(),
            scale: Scale::Log,
            range: (-12.0, 3.0),
            desc: String::new(),
        };
        let t = ticks(&a, 6);
        assert!(t.bold.iter().all(|v| v.fract() == 0.0));
        assert!(t.bold.len() >= 5);
        assert_eq!(label(-12.0, &a, &t), "10⁻¹²");
    }
}
