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
    ticks(&mut img, grid, s);
    mark_origin(&mut img, grid, s); // over a tick where the origin lies on an edge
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40 × 30 grid (rows along y from −2 m, cols along x from 0) of 10 cm cells.
    fn grid() -> Grid {
        Grid {
            resolution: 0.1,
            x0: 0.0,
            y0: -2.0,
            rows: 40,
            cols: 30,
            ground_z: 0.0,
            max_range: 10.0,
        }
    }

    #[test]
    fn drawn_forward_up_with_y_to_the_left() {
        let g = grid();
        let mut cost = vec![50i8; g.rows * g.cols];
        // lethal: the cell farthest ahead (last column) and leftmost (last row)
        cost[(g.rows - 1) * g.cols + g.cols - 1] = LETHAL;
        // unknown: the nearest, rightmost cell (row 0, column 0)
        cost[0] = UNKNOWN;
        let bev = Bev {
            rows: g.rows,
            cols: g.cols,
            nonground: vec![0.0; cost.len()],
            preference: vec![0.0; cost.len()],
            cost,
        };
        let img = draw(&bev, &g);
        let s = cell_pixels(g.rows, g.cols);
        assert_eq!(
            img.dimensions(),
            (40 * s, 30 * s),
            "width: y cells, height: x cells"
        );
        // far-left is the top-left corner, near-right the bottom-right corner
        assert_eq!(img.get_pixel(s / 2, s / 2).0, LETHAL_RGB);
        let (w, h) = img.dimensions();
        assert_eq!(img.get_pixel(w - 1 - s / 2, h - 1 - s / 2).0, UNKNOWN_RGB);
        // the base origin (x = 0, y = 0) is on the bottom edge, halfway across: the mark
        assert_eq!(img.get_pixel(20 * s, h - 1).0, MARK_RGB);
        // a graded cell in the middle has cost 50's colour
        assert_eq!(img.get_pixel(10 * s + 1, 10 * s + 1).0, cost_colour(50));
    }

    #[test]
    fn colours_run_from_green_to_red() {
        let (good, bad) = (cost_colour(1), cost_colour(99));
        assert!(good[1] > good[0], "cost 1 is green: {good:?}");
        assert!(bad[0] > bad[1], "cost 99 is red: {bad:?}");
        assert_ne!(cost_colour(LETHAL), cost_colour(99));
        assert_eq!(cost_colour(UNKNOWN), UNKNOWN_RGB);
    }
}
