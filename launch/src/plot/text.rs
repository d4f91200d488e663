//! Text for the figures without any font on the system: a subset of DejaVu Sans (Latin, Greek,
//! sub/superscripts, math operators; licence in `launch/assets/DejaVuSans-LICENSE.txt`) is
//! compiled into the binary, measured with `ab_glyph` for the layout of both backends, and
//! rasterised by [`Fonted`] for the bitmap. SVG text stays `<text>` elements (the viewer's font
//! draws them), so the SVG needs no font either. The same bytes on every machine keep the
//! output byte for byte reproducible.

use ab_glyph::{Font, FontRef, GlyphId, PxScale, ScaleFont, point};
use plotters::prelude::*;
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind,
};
use std::sync::OnceLock;

static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans-ptbc.ttf");

/// Font family written into the SVG; the PNG always uses the embedded font.
pub const FAMILY: &str = "DejaVu Sans,Verdana,Arial,sans-serif";

/// plotters' text sizes are 1.24 × the em size (its SVG backend writes `size / 1.24`).
const SIZE_PER_EM: f64 = 1.24;

fn font() -> &'static FontRef<'static> {
    static F: OnceLock<FontRef<'static>> = OnceLock::new();
    F.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).expect("embedded font is valid"))
}

fn px_scale(em: f32) -> PxScale {
    let f = font();
    let upem = f.units_per_em().unwrap_or(2048.0);
    PxScale::from(em * f.height_unscaled() / upem)
}

/// Glyphs of `text` at em size `em`, with their pen positions, and the advance width.
fn layout(text: &str, em: f32) -> (Vec<(GlyphId, f32)>, f32) {
    let sf = font().as_scaled(px_scale(em));
    let mut x = 0.0f32;
    let mut prev: Option<GlyphId> = None;
    let mut out = Vec::with_capacity(text.len());
    for c in text.chars() {
        let id = sf.glyph_id(c);
        if let Some(p) = prev {
            x += sf.kern(p, id);
        }
        out.push((id, x));
        x += sf.h_advance(id);
        prev = Some(id);
    }
    (out, x)
}

/// Width and height in pixels of `text` at plotters size `size`.
/// `text` with the characters the embedded font lacks written out (`Cᵀ` → `C^T`, `≼` → `<=`),
/// for text that comes from elsewhere (the conditions' statements) rather than the figures.
pub fn drawable(text: &str) -> String {
    let f = font();
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            _ if c.is_whitespace() || f.glyph_id(c).0 != 0 => out.push(c),
            'ᵀ' => out.push_str("^T"),
            '≼' => out.push_str("<="),
            '≽' => out.push_str(">="),
            _ => out.push('?'),
        }
    }
    out
}

pub fn text_size(text: &str, size: f64) -> (u32, u32) {
    let em = (size / SIZE_PER_EM) as f32;
    let (_, w) = layout(text, em);
    (w.ceil() as u32, em.ceil() as u32)
}

/// Baseline offset from the anchor, as the SVG backend places it (`dy` of its `<text>`).
fn baseline_dy(v: VPos, em: f32) -> f32 {
    // 1 ex of DejaVu Sans = 0.545 em.
    match v {
        VPos::Top => 0.76 * em,
        VPos::Center => 0.5 * 0.545 * em,
        VPos::Bottom => -0.5 * 0.545 * em,
    }
}

/// A backend that measures text with the embedded font and, when `raster`, draws it too.
pub struct Fonted<B: DrawingBackend> {
    pub inner: B,
    pub raster: bool,
}

impl<B: DrawingBackend> DrawingBackend for Fonted<B> {
    type ErrorType = B::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.present()
    }
    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }
    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }
    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }
    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        let w = style.stroke_width();
        let color = style.color();
        if !self.raster || w <= 1 || color.alpha < 1.0 {
            return self.inner.draw_path(path, style);
        }
        // plotters fills a wide polyline as one polygon, scanning every edge for every row:
        // slow for thousands of vertices. Stamp a disc along each segment instead (opaque
        // colour, so overdraw is harmless; the PNG is supersampled, which anti-aliases it).
        let r = f64::from(w) / 2.0;
        let ri = r.ceil() as i32;
        let mut disc = Vec::new();
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                let (fx, fy) = (f64::from(dx) + 0.5, f64::from(dy) + 0.5);
                if fx * fx + fy * fy <= r * r + 0.25 {
                    disc.push((dx, dy));
                }
            }
        }
        let (bw, bh) = self.inner.get_size();
        let mut prev: Option<BackendCoord> = None;
        let stamp = |p: BackendCoord, inner: &mut B| {
            for &(dx, dy) in &disc {
                let (x, y) = (p.0 + dx, p.1 + dy);
                if x >= 0 && y >= 0 && (x as u32) < bw && (y as u32) < bh {
                    inner.draw_pixel((x, y), color)?;
                }
            }
            Ok(())
        };
        for p in path {
            match prev {
                None => stamp(p, &mut self.inner)?,
                Some(a) => {
                    let n = (p.0 - a.0).abs().max((p.1 - a.1).abs());
                    for k in 1..=n {
                        let f = f64::from(k) / f64::from(n);
                        let q = (
                            a.0 + (f64::from(p.0 - a.0) * f).round() as i32,
                            a.1 + (f64::from(p.1 - a.1) * f).round() as i32,
                        );
                        stamp(q, &mut self.inner)?;
                    }
                }
            }
            prev = Some(p);
        }
        Ok(())
    }
    fn draw_circle<S: BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }
    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }
    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn estimate_text_size<S: BackendTextStyle>(
        &self,
        text: &str,
        style: &S,
    ) -> Result<(u32, u32), DrawingErrorKind<B::ErrorType>> {
        Ok(text_size(text, style.size()))
    }

    fn draw_text<S: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<B::ErrorType>> {
        if !self.raster {
            return self.inner.draw_text(text, style, pos);
        }
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let em = (style.size() / SIZE_PER_EM) as f32;
        let (glyphs, width) = layout(text, em);
        let anchor = style.anchor();
        let dx = match anchor.h_pos {
            HPos::Left => 0.0,
            HPos::Center => -width / 2.0,
            HPos::Right => -width,
        };
        let dy = baseline_dy(anchor.v_pos, em);
        let trans = style.transform();
        let scale = px_scale(em);
        let f = font();
        let mut pixels: Vec<(i32, i32, f32)> = Vec::new();
        for (id, x) in glyphs {
            let g = id.with_scale_and_position(scale, point(dx + x, dy));
            if let Some(o) = f.outline_glyph(g) {
                let b = o.px_bounds();
                let (bx, by) = (b.min.x as i32, b.min.y as i32);
                o.draw(|px, py, cov| {
                    if cov > 0.0 {
                        pixels.push((bx + px as i32, by + py as i32, cov.min(1.0)));
                    }
                });
            }
        }
        for (lx, ly, cov) in pixels {
            let (rx, ry) = trans.transform(lx, ly);
            self.inner.draw_pixel(
                (pos.0 + rx, pos.1 + ry),
                BackendColor {
                    alpha: color.alpha * f64::from(cov),
                    rgb: color.rgb,
                },
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_character_the_figures_use_is_in_the_font() {
        let f = font();
        for c in "t [s] ŷᵢ₁₂₃ yᵢ − ωᵢ̂ uᵢ E(t) ‖·‖ ≈ × 10⁻¹²³⁴⁵⁶⁷⁸⁹⁰ αμνσ V₁V₂ – — … ∝ ≤ ≥ λρ²"
            .chars()
            .filter(|c| !c.is_whitespace())
        {
            assert_ne!(
                f.glyph_id(c).0,
                0,
                "no glyph for {c:?} (U+{:04X})",
                c as u32
            );
        }
    }

    #[test]
    fn the_conditions_are_drawable() {
        assert_eq!(
            drawable("KᵀK·Q + QᵀKᵀK ≼ KᵀK, ρ² > 0"),
            "K^TK·Q + Q^TK^TK <= K^TK, ρ² > 0"
        );
        assert_eq!(drawable("\u{10FFFF}"), "?");
    }

    #[test]
    fn text_width_grows_with_text_and_size() {
        let (a, h) = text_size("t [s]", 20.0);
        let (b, _) = text_size("t [s] t [s]", 20.0);
        let (c, _) = text_size("t [s]", 40.0);
        assert!(a > 10 && b > a && c > a && h > 10);
    }
}
