//! The overlay renderer: the student's maps drawn over the photo (`travpro score --save png`'s
//! picture, the studio's views, the web demo's canvas), with the legend band below it. Pixels in,
//! pixels out: no files, no GPU, so every front end draws the same image.

use crate::model::Maps;
use anyhow::{bail, Result};
use image::{Rgb, RgbImage};

/// Bilinear (align_corners = false) upsampling of a [gh, gw] map to [h, w].
pub fn upsample(map: &[f32], gh: usize, gw: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; h * w];
    let src = |y: usize, len: usize, out_len: usize| -> (usize, usize, f32) {
        let s = ((y as f32 + 0.5) * len as f32 / out_len as f32 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(len - 1);
        let i1 = (i0 + 1).min(len - 1);
        (i0, i1, s - i0 as f32)
    };
    for y in 0..h {
        let (y0, y1, fy) = src(y, gh, h);
        for x in 0..w {
            let (x0, x1, fx) = src(x, gw, w);
            let top = map[y0 * gw + x0] * (1.0 - fx) + map[y0 * gw + x1] * fx;
            let bot = map[y1 * gw + x0] * (1.0 - fx) + map[y1 * gw + x1] * fx;
            out[y * w + x] = top * (1.0 - fy) + bot * fy;
        }
    }
    out
}

/// How the overlay maps preference to colour: `per-image` (min–max of each image's d, so only
/// the order within an image reads) or `fixed:LO,HI` (LO → dark purple, HI → yellow for every
/// image, so a folder's overlays compare).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Scale {
    #[default]
    PerImage,
    Fixed(f32, f32),
}

impl std::str::FromStr for Scale {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Scale> {
        if s == "per-image" {
            return Ok(Scale::PerImage);
        }
        let Some(range) = s.strip_prefix("fixed:") else {
            bail!("--scale {s:?}: expected per-image or fixed:LO,HI (e.g. fixed:-2,2)");
        };
        let parsed = range.split_once(',').and_then(|(a, b)| {
            Some((a.trim().parse::<f32>().ok()?, b.trim().parse::<f32>().ok()?))
        });
        match parsed {
            Some((lo, hi)) if lo.is_finite() && hi.is_finite() && lo < hi => {
                Ok(Scale::Fixed(lo, hi))
            }
            _ => bail!("--scale {s:?}: fixed:LO,HI needs two finite numbers with LO < HI"),
        }
    }
}

/// How the overlay is drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OverlayOptions {
    pub scale: Scale,
    /// a band below the photo with the colour bar (LO … HI) and the π ramp
    pub legend: bool,
}

impl Default for OverlayOptions {
    fn default() -> OverlayOptions {
        OverlayOptions {
            scale: Scale::PerImage,
            legend: true,
        }
    }
}

/// Opacity of the colour over the photo.
const OVERLAY_ALPHA: f32 = 0.6;
/// The colour non-ground is tinted towards.
const NONGROUND_RGB: [f32; 3] = [230.0, 30.0, 30.0];
/// At most this share of the colour is replaced by [`NONGROUND_RGB`] (at π ≥ 0.75).
const NONGROUND_TINT: f32 = 0.7;

/// The soft non-ground tint: 0 for π ≤ 0.25, rising linearly to `NONGROUND_TINT` at π ≥ 0.75.
pub fn nonground_tint(pi: f32) -> f32 {
    NONGROUND_TINT * ((pi - 0.25) / 0.5).clamp(0.0, 1.0)
}

/// The colour (before blending over the photo) of preference position `t` ∈ [0, 1] (viridis)
/// at non-ground probability `pi`.
pub fn overlay_colour(t: f32, pi: f32) -> [f32; 3] {
    let c = colorous::VIRIDIS.eval_continuous(t.clamp(0.0, 1.0) as f64);
    let s = nonground_tint(pi);
    let v = [c.r as f32, c.g as f32, c.b as f32];
    [0, 1, 2].map(|k| (1.0 - s) * v[k] + s * NONGROUND_RGB[k])
}

/// The (lo, hi) an overlay of `maps` uses.
pub fn scale_range(maps: &Maps, scale: Scale) -> (f32, f32) {
    match scale {
        Scale::Fixed(lo, hi) => (lo, hi),
        Scale::PerImage => maps
            .preference
            .iter()
            .filter(|v| v.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            }),
    }
}

/// Height in pixels of the legend band below an overlay `width` pixels wide.
pub fn legend_height(width: u32) -> u32 {
    16 * legend_unit(width)
}

fn legend_unit(width: u32) -> u32 {
    (width / 256).max(1)
}

/// The overlay: preference upsampled (bilinear) to the image size, coloured with viridis from
/// dark purple (LO) to yellow (HI) of `opts.scale`, tinted towards red where π (non-ground) is
/// high ([`nonground_tint`]), blended at 60 % over the photo; with `opts.legend`, a band below the
/// photo holds the colour bar labelled LO and HI and the π ramp from 0 to 1.
pub fn overlay_with(img: &RgbImage, maps: &Maps, opts: &OverlayOptions) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (gh, gw) = (maps.grid_h, maps.grid_w);
    let d = upsample(&maps.preference, gh, gw, h, w);
    let pi = upsample(&maps.nonground, gh, gw, h, w);
    let (lo, hi) = scale_range(maps, opts.scale);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let band = if opts.legend {
        legend_height(w as u32)
    } else {
        0
    };
    let mut out = RgbImage::new(w as u32, h as u32 + band);
    for (i, px) in img.pixels().enumerate() {
        let rgb = overlay_colour((d[i] - lo) / span, pi[i]);
        let a = OVERLAY_ALPHA;
        out.put_pixel(
            (i % w) as u32,
            (i / w) as u32,
            Rgb([0, 1, 2].map(|k| {
                (a * rgb[k] + (1.0 - a) * px[k] as f32)
                    .round()
                    .clamp(0.0, 255.0) as u8
            })),
        );
    }
    if opts.legend {
        draw_legend(&mut out, h as u32, lo, hi, true);
    }
    out
}

/// What the studio draws of a frame: the overlay ([`overlay_with`], `score --save png`'s
/// image), or one map alone at the image's size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    Overlay,
    /// d (d′ with a site), viridis from LO to HI of the scale
    Preference,
    /// π, viridis from 0 to 1
    NonGround,
}

/// `img` drawn as `view`; the map views' legend band holds the colour bar with its two ends.
pub fn render(img: &RgbImage, maps: &Maps, view: View, opts: &OverlayOptions) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (values, (lo, hi)) = match view {
        View::Overlay => return overlay_with(img, maps, opts),
        View::Preference => (&maps.preference, scale_range(maps, opts.scale)),
        View::NonGround => (&maps.nonground, (0.0, 1.0)),
    };
    let v = upsample(values, maps.grid_h, maps.grid_w, h, w);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let band = if opts.legend {
        legend_height(w as u32)
    } else {
        0
    };
    let mut out = RgbImage::new(w as u32, h as u32 + band);
    for (i, x) in v.iter().enumerate() {
        let rgb = overlay_colour((x - lo) / span, 0.0);
        let px = Rgb(rgb.map(|c| c.round().clamp(0.0, 255.0) as u8));
        out.put_pixel((i % w) as u32, (i / w) as u32, px);
    }
    if opts.legend {
        draw_legend(&mut out, h as u32, lo, hi, false);
    }
    out
}

/// [`overlay_with`] at the default options (per-image scale, legend).
pub fn overlay(img: &RgbImage, maps: &Maps) -> RgbImage {
    overlay_with(img, maps, &OverlayOptions::default())
}

/// The colour bar's first and last column (inclusive) in an overlay `width` pixels wide: column
/// `x` shows viridis at `(x − x0) / (x1 − x0)`.
pub fn legend_bar_columns(width: u32) -> (u32, u32) {
    let u = legend_unit(width);
    (2 * u, (width * 3 / 5).max(2 * u + 1))
}

/// The π ramp's first and last column: column `x` shows the colour of the bar's middle (viridis
/// 0.5) at π = `(x − x0) / (x1 − x0)`.
pub fn legend_pi_columns(width: u32) -> (u32, u32) {
    let u = legend_unit(width);
    let x0 = width * 3 / 5 + 8 * u;
    (
        x0.min(width.saturating_sub(1)),
        width
            .saturating_sub(2 * u + 1)
            .max(x0.min(width.saturating_sub(1))),
    )
}

/// Rows (first, last) of the bars in the band that starts at `top`.
pub fn legend_bar_rows(top: u32, width: u32) -> (u32, u32) {
    let u = legend_unit(width);
    (top + 2 * u, top + 8 * u - 1)
}

const LEGEND_BG: [u8; 3] = [24, 24, 24];
const LEGEND_FG: [u8; 3] = [235, 235, 235];

fn draw_legend(out: &mut RgbImage, top: u32, lo: f32, hi: f32, pi_ramp: bool) {
    let w = out.width();
    let u = legend_unit(w);
    for y in top..out.height() {
        for x in 0..w {
            out.put_pixel(x, y, Rgb(LEGEND_BG));
        }
    }
    let (r0, r1) = legend_bar_rows(top, w);
    let fill = |out: &mut RgbImage, (x0, x1): (u32, u32), colour: &dyn Fn(f32) -> [f32; 3]| {
        for x in x0..=x1.min(w - 1) {
            let t = if x1 > x0 {
                (x - x0) as f32 / (x1 - x0) as f32
            } else {
                0.0
            };
            let c = colour(t).map(|v| v.round().clamp(0.0, 255.0) as u8);
            for y in r0..=r1 {
                out.put_pixel(x, y, Rgb(c));
            }
        }
    };
    let bar = legend_bar_columns(w);
    fill(out, bar, &|t| overlay_colour(t, 0.0));
    let pi = legend_pi_columns(w);
    let pi_ramp = pi_ramp && pi.1 > pi.0;
    if pi_ramp {
        fill(out, pi, &|t| overlay_colour(0.5, t));
    }
    let text_y = r1 + 1 + u;
    draw_text(out, bar.0, text_y, u, &label(lo));
    let hi_text = label(hi);
    let hi_x = (bar.1 + 1).saturating_sub(text_width(&hi_text, u));
    draw_text(out, hi_x, text_y, u, &hi_text);
    if pi_ramp {
        draw_text(out, pi.0, text_y, u, "π 0");
        draw_text(
            out,
            (pi.1 + 1).saturating_sub(text_width("1", u)),
            text_y,
            u,
            "1",
        );
    }
}

/// A scale end as the legend prints it: 3 significant decimals, exponent form outside 0.01…1000.
fn label(v: f32) -> String {
    if v == 0.0 || (0.01..1000.0).contains(&v.abs()) {
        format!("{v:.3}")
    } else {
        format!("{v:.2e}")
    }
}

/// 3×5 glyphs (π: 5×5), one row per 3 (5) bits, top row first: (width, rows).
fn glyph(c: char) -> (u32, [u8; 5]) {
    if c == 'π' {
        return (5, [31, 10, 10, 10, 10]);
    }
    let rows = match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => [0; 5],
    };
    (3, rows)
}

fn text_width(s: &str, u: u32) -> u32 {
    s.chars()
        .map(|c| glyph(c).0 + 1)
        .sum::<u32>()
        .saturating_sub(1)
        * u
}

fn draw_text(out: &mut RgbImage, x: u32, y: u32, u: u32, s: &str) {
    let mut cx = x;
    for c in s.chars() {
        let (gw, rows) = glyph(c);
        for (row, bits) in rows.iter().enumerate() {
            for col in 0..gw {
                if bits & (1 << (gw - 1 - col)) == 0 {
                    continue;
                }
                for dy in 0..u {
                    for dx in 0..u {
                        let (px, py) = (cx + col * u + dx, y + row as u32 * u + dy);
                        if px < out.width() && py < out.height() {
                            out.put_pixel(px, py, Rgb(LEGEND_FG));
                        }
                    }
                }
            }
        }
        cx += (gw + 1) * u;
    }
}
