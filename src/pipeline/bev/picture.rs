//! `<stem>.costmap.png`: the costmap drawn for people, forward-up (x grows up the image, y to the
//! left, as a driver sees the ground ahead): cost from green (1) through yellow to red (99),
//! lethal black, unknown grey, the camera's field of view outlined in white, the base frame's
//! origin marked with a cross and 1 m ticks along the left (x) and bottom (y) edges.

use super::{Bev, Grid, LETHAL, UNKNOWN};
use image::{Rgb, RgbImage};

const UNKNOWN_RGB: [u8; 3] = [128, 128, 128];
const LETHAL_RGB: [u8; 3] = [20, 20, 20];
const OUTLINE_RGB: [u8; 3] = [255, 255, 255];
const MARK_RGB: [u8; 3] = [30, 144, 255];

/// Pixels per cell: the picture's long side near 480 px, 1 to 8 px a cell.
pub fn cell_pixels(rows: usize, cols: usize) -> u32 {
    (480 / rows.max(cols).max(1)).clamp(1, 8) as u32
}

/// The colour of one cost.
pub fn cost_colour(cost: i8) -> [u8; 3] {
    match cost {
        UNKNOWN => UNKNOWN_RGB,
        LETHAL => LETHAL_RGB,
        c => {
            let t = 1.0 - (c.clamp(1, 99) as f64 - 1.0) / 98.0;
            let k = colorous::RED_YELLOW_GREEN.eval_continuous(t);
            [k.r, k.g, k.b]
        }
    }
}

/// The picture of `bev` on `grid`.
pub fn draw(bev: &Bev, grid: &Grid) -> RgbImage {
    let (rows, cols) = (bev.rows, bev.cols);
    let s = cell_pixels(rows, cols);
    let (w, h) = (rows as u32 * s, cols as u32 * s);
    // picture pixel → cell: column px holds y row rows − 1 − px/s, row py holds x column
    // cols − 1 − py/s
    let cell = |px: u32, py: u32| -> (usize, usize) {
        (rows - 1 - (px / s) as usize, cols - 1 - (py / s) as usize)
    };
    let seen = |r: usize, c: usize| bev.cost[r * cols + c] != UNKNOWN;
    let mut img = RgbImage::from_fn(w, h, |px, py| {
        let (r, c) = cell(px, py);
        Rgb(cost_colour(bev.cost[r * cols + c]))
    });
    for py in 0..h {
        for px in 0..w {
            let (r, c) = cell(px, py);
            if !seen(r, c) {
                continue;
            }
            let edge = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)]
                .iter()
                .any(|&(dx, dy)| {
                    let (qx, qy) = (px as i64 + dx, py as i64 + dy);
                    if qx < 0 || qy < 0 || qx >= w as i64 || qy >= h as i64 {
                        return false;
                    }
                    let (qr, qc) = cell(qx as u32, qy as u32);
                    !seen(qr, qc)
                });
            if edge {
                img.put_pixel(px, py, Rgb(OUTLINE_RGB));
            }
        }
    }
    mark_origin(&mut img, grid, s);
    ticks(&mut img, grid, s);
    img
}

/// The picture pixel of base-frame point (x, y), if inside.
fn pixel_of(grid: &Grid, s: u32, x: f64, y: f64, w: u32, h: u32) -> Option<(u32, u32)> {
    let c = (x - grid.x0) / grid.resolution;
    let r = (y - grid.y0) / grid.resolution;
    let px = ((grid.rows as f64 - r) * s as f64).floor();
    let py = ((grid.cols as f64 - c) * s as f64).floor();
    // a point on the grid's edge (the base origin at x = 0, say) is drawn on its last pixel
    let on = |a: f64, n: u32| (-1.0..=n as f64).contains(&a);
    (on(px, w) && on(py, h)).then_some((
        px.clamp(0.0, w as f64 - 1.0) as u32,
        py.clamp(0.0, h as f64 - 1.0) as u32,
    ))
}

fn mark_origin(img: &mut RgbImage, grid: &Grid, s: u32) {
    let (w, h) = img.dimensions();
    let Some((cx, cy)) = pixel_of(grid, s, 0.0, 0.0, w, h) else {
        return;
    };
    let arm = (3 * s).max(6) as i64;
    for d in -arm..=arm {
        for (x, y) in [(cx as i64 + d, cy as i64), (cx as i64, cy as i64 + d)] {
            if x >= 0 && y >= 0 && x < w as i64 && y < h as i64 {
                img.put_pixel(x as u32, y as u32, Rgb(MARK_RGB));
            }
        }
    }
}

fn ticks(img: &mut RgbImage, grid: &Grid, s: u32) {
    let (w, h) = img.dimensions();
    let len = (2 * s).max(4);
    let metres = |lo: f64, n: usize| {
        let hi = lo + n as f64 * grid.resolution;
        (lo.ceil() as i64..=hi.floor() as i64).map(|m| m as f64)
    };
    // x ticks on the left edge, y ticks on the bottom edge
    for x in metres(grid.x0, grid.cols) {
        let py = ((grid.cols as f64 - (x - grid.x0) / grid.resolution) * s as f64).round() as i64;
        for px in 0..len.min(w) {
            if (0..h as i64).contains(&py) {
                img.put_pixel(px, py as u32, Rgb(OUTLINE_RGB));
            }
        }
    }
    for y in metres(grid.y0, grid.rows) {
        let px = ((grid.rows as f64 - (y - grid.y0) / grid.resolution) * s as f64).round() as i64;
        for py in h.saturating_sub(len)..h {
            if (0..w as i64).contains(&px) {
                img.put_pixel(px as u32, py, Rgb(OUTLINE_RGB));
            }
        }
    }
}
