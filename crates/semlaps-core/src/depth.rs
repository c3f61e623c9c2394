//! Depth images as the segmentation network takes them.
//!
//! Sensors that register depth to the colour camera (the HoloLens, Azure Kinect-style
//! pipelines) leave a moiré of one-pixel lines and dots without depth where the
//! re-projected depth pixels do not cover the colour grid. A network trained on depth
//! without such a pattern reads those lines as edges everywhere. Integration ignores
//! invalid pixels and needs nothing; the network input fills the one-pixel gaps.

use crate::{Error, Result};

/// Pairs of opposite neighbours, as (dx, dy) of one side: left-right, up-down, and the
/// two diagonals.
const OPPOSITE: [(isize, isize); 4] = [(1, 0), (0, 1), (1, 1), (1, -1)];

/// `depth` (row-major, `width` x `height`, metres, invalid where not a positive finite
/// number) with its one-pixel gaps filled: an invalid pixel whose two neighbours on
/// opposite sides (left and right, above and below, or across a diagonal) are both
/// valid takes the mean of all such pairs; neighbours outside the image count as
/// invalid. Wider holes stay as they are (0), so a hole's rim is never smeared inwards.
/// Valid pixels are copied unchanged. One pass: a filled pixel does not fill its
/// neighbours.
pub fn fill_thin_holes(depth: &[f32], width: usize, height: usize) -> Result<Vec<f32>> {
    if width.checked_mul(height) != Some(depth.len()) {
        return Err(Error::invalid(format!(
            "a {width}x{height} depth image has {} pixels, got {}",
            width.saturating_mul(height),
            depth.len()
        )));
    }
    // The image with invalid pixels as 0, inside a frame of zeros one pixel wide, so
    // that every pixel's eight neighbours are plain offsets.
    let pw = width + 2;
    let mut padded = vec![0f32; pw * (height + 2)];
    for (row, src) in padded.chunks_exact_mut(pw).skip(1).zip(depth.chunks_exact(width.max(1))) {
        for (p, &v) in row[1..=width].iter_mut().zip(src) {
            *p = if v.is_finite() && v > 0.0 { v } else { 0.0 };
        }
    }
    let offsets = OPPOSITE.map(|(dx, dy)| dx + dy * pw as isize);
    let mut out = vec![0f32; depth.len()];
    let (mut sum, mut pairs) = (vec![0f32; width], vec![0f32; width]);
    for (y, out_row) in out.chunks_exact_mut(width.max(1)).enumerate() {
        let row = (y + 1) * pw + 1;
        sum.fill(0.0);
        pairs.fill(0.0);
        // Branch-free per pixel (holes fall in no predictable pattern), so it vectorises.
        for o in offsets {
            let before = &padded[row.wrapping_add_signed(-o)..][..width];
            let after = &padded[row.wrapping_add_signed(o)..][..width];
            for (((s, n), &a), &b) in sum.iter_mut().zip(pairs.iter_mut()).zip(before).zip(after) {
                let both = (a > 0.0) & (b > 0.0);
                *s += if both { a + b } else { 0.0 };
                *n += if both { 2.0 } else { 0.0 };
            }
        }
        for (((o, &v), &s), &n) in out_row.iter_mut().zip(&padded[row..row + width]).zip(&sum).zip(&pairs) {
            let mean = if n > 0.0 { s / n } else { 0.0 };
            *o = if v > 0.0 { v } else { mean };
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted plane's depth, linear in the pixel: the mean of two opposite neighbours is exact.
    fn ramp(width: usize, height: usize) -> Vec<f32> {
        (0..width * height).map(|i| 1.0 + 0.01 * (i % width) as f32 + 0.02 * (i / width) as f32).collect()
    }

    #[test]
    fn one_pixel_lines_and_dots_are_filled_exactly_on_a_plane() {
        let (w, h) = (40, 30);
        let truth = ramp(w, h);
        let mut holed = truth.clone();
        for (i, d) in holed.iter_mut().enumerate() {
            let (x, y) = (i % w, i / w);
            // Lines every 5 rows and 7 columns, as a registration moiré leaves them.
            if (y % 5 == 2 || x % 7 == 3) && x > 0 && y > 0 && x < w - 1 && y < h - 1 {
                *d = 0.0;
            }
        }
        holed[w * 10 + 10] = f32::NAN;
        let filled = fill_thin_holes(&holed, w, h).unwrap();
        for i in 0..w * h {
            assert!((filled[i] - truth[i]).abs() < 1e-5, "pixel {i}: {} vs {}", filled[i], truth[i]);
        }
    }

    #[test]
    fn wide_holes_and_the_border_stay_invalid_and_valid_pixels_are_unchanged() {
        let (w, h) = (20, 16);
        let truth = ramp(w, h);
        let mut holed = truth.clone();
        // A 4x3 hole: only its corners have a valid pair (across a diagonal).
        let hole = |x: usize, y: usize| (6..10).contains(&x) && (5..8).contains(&y);
        let corner = |x: usize, y: usize| (x == 6 || x == 9) && (y == 5 || y == 7);
        for (i, d) in holed.iter_mut().enumerate() {
            if hole(i % w, i / w) {
                *d = 0.0;
            }
        }
        holed[3] = 0.0; // on the top row: only its left-right pair lies in the image
        holed[w * 9] = -1.0; // on the left column: only its up-down pair
        holed[0] = f32::INFINITY; // a corner: no pair at all
        let filled = fill_thin_holes(&holed, w, h).unwrap();
        for i in 0..w * h {
            let (x, y) = (i % w, i / w);
            if hole(x, y) && corner(x, y) {
                assert!((filled[i] - truth[i]).abs() < 1e-5, "corner ({x}, {y})");
            } else if hole(x, y) {
                assert_eq!(filled[i], 0.0, "({x}, {y}) inside the wide hole");
            }
        }
        assert!((filled[3] - truth[3]).abs() < 1e-6);
        assert!((filled[w * 9] - truth[w * 9]).abs() < 1e-6);
        assert_eq!(filled[0], 0.0);
        for i in 0..w * h {
            if holed[i] > 0.0 && holed[i].is_finite() {
                assert_eq!(filled[i], holed[i]);
            }
        }
    }

    #[test]
    fn a_pixel_count_that_is_not_the_image_size_is_refused() {
        let err = fill_thin_holes(&[1.0; 11], 4, 3).unwrap_err();
        assert!(err.to_string().contains("4x3"), "{err}");
    }
}
