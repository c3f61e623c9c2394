//! A segmentation network's class scores, as planes (one per class, as the network
//! writes them), turned into what fusion reads: probabilities interleaved per pixel, and
//! each pixel's most likely class, at the network's resolution or bilinearly upsampled.

use rayon::prelude::*;

use super::has_avx2_fma;
use crate::{Error, Result};

/// What a segmentation net's class scores are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scores {
    /// Probabilities: taken as they are.
    Probabilities,
    /// Logits: each pixel's probabilities are their softmax. (onnxruntime's own Softmax
    /// over the class axis took 48 of the LPN's 76 ms per 320x240 frame.)
    Logits,
}

/// A network's class scores as planes (`classes` planes of `pixels` values, as a
/// segmentation net outputs them) turned into what fusion reads, `classes` probabilities
/// per pixel, together with each pixel's most likely class (the first of equal scores).
/// Natively, in parallel over runs of pixels that stay in cache: numpy's transposing
/// copy and argmax along the strided axis took 9 ms for a 21x240x320 image.
pub fn class_planes_to_pixels(planes: &[f32], classes: usize, scores: Scores) -> Result<(Vec<f32>, Vec<u8>)> {
    if !(1..=256).contains(&classes) || planes.len() % classes != 0 {
        return Err(Error::invalid(format!("{} scores do not split into {classes} class planes", planes.len())));
    }
    let pixels = planes.len() / classes;
    let mut interleaved = vec![0f32; planes.len()];
    let mut labels = vec![0u8; pixels];
    let avx2 = has_avx2_fma();
    interleaved.par_chunks_mut(PIXEL_RUN * classes).zip(labels.par_chunks_mut(PIXEL_RUN)).enumerate().for_each_init(
        Vec::new,
        |scratch, (r, (out, lab))| {
            let run = PlaneRun { planes, pixels, classes, start: r * PIXEL_RUN };
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the CPU has AVX2 and FMA (`has_avx2_fma`).
                return unsafe { run.write_avx2(out, lab, scores, scratch) };
            }
            let _ = avx2;
            run.write(out, lab, scores, scratch)
        },
    );
    Ok((interleaved, labels))
}

/// The most likely class of each pixel of the network's class scores (`classes` planes of
/// `size` = (height, width)) bilinearly upsampled to `out` = (height, width), with pixel
/// centres at half-integers and the edges clamped (torch's `interpolate(...,
/// align_corners=False)`): the labels of the upsampled logits, without upsampling them
/// all. The first of equal scores wins; NaN scores never do.
pub fn upsampled_labels(planes: &[f32], classes: usize, size: (usize, usize), out: (usize, usize)) -> Result<Vec<u8>> {
    let ((height, width), (out_height, out_width)) = (size, out);
    if !(1..=256).contains(&classes) || height == 0 || width == 0 || out_height == 0 || out_width == 0 {
        return Err(Error::invalid(format!(
            "cannot upsample {classes} class planes of {height}x{width} to {out_height}x{out_width}"
        )));
    }
    let pixels = height * width;
    if planes.len() != classes * pixels {
        return Err(Error::invalid(format!("{} scores are not {classes} planes of {height}x{width}", planes.len())));
    }
    let (across, down) = (bilinear_taps(width, out_width), bilinear_taps(height, out_height));
    let mut labels = vec![0u8; out_height * out_width];
    labels.par_chunks_mut(out_width).zip(down.par_iter()).for_each_init(
        || (vec![0f32; width], vec![0f32; out_width], vec![0f32; out_width], vec![0u32; out_width]),
        |(row, scores, best, first), (out, &(y0, y1, wy))| {
            best.fill(f32::NEG_INFINITY);
            first.fill(0);
            for c in 0..classes {
                // The class's input row at this output row's height, then each output pixel
                // between its two input columns, then a branch-free running arg-max (u32
                // like the scores, so that the selects vectorise).
                let plane = &planes[c * pixels..(c + 1) * pixels];
                let (above, below) = (&plane[y0 * width..(y0 + 1) * width], &plane[y1 * width..(y1 + 1) * width]);
                for ((r, &a), &b) in row.iter_mut().zip(above).zip(below) {
                    *r = a + wy * (b - a);
                }
                for (v, &(x0, x1, wx)) in scores.iter_mut().zip(&across) {
                    *v = row[x0] + wx * (row[x1] - row[x0]);
                }
                for ((b, f), &v) in best.iter_mut().zip(first.iter_mut()).zip(scores.iter()) {
                    let better = v > *b;
                    *b = if better { v } else { *b };
                    *f = if better { c as u32 } else { *f };
                }
            }
            for (label, &f) in out.iter_mut().zip(first.iter()) {
                *label = f as u8;
            }
        },
    );
    Ok(labels)
}

/// Along one axis of a bilinear resize from `from` to `to` pixels (centres at
/// half-integers, edges clamped): each output pixel's two input pixels and the weight of
/// the second.
fn bilinear_taps(from: usize, to: usize) -> Vec<(usize, usize, f32)> {
    let scale = from as f64 / to as f64;
    (0..to)
        .map(|o| {
            let at = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let first = (at.floor() as usize).min(from - 1);
            (first, (first + 1).min(from - 1), (at - first as f64).min(1.0) as f32)
        })
        .collect()
}

/// Pixels per run of `class_planes_to_pixels`: a run's scores, its interleaved output
/// (21 classes: 11 KB) and its scratch stay in the first-level cache, so the strided
/// writes of the transpose cost little (1024 pixels per run took twice as long).
const PIXEL_RUN: usize = 128;

/// One run of pixels of `class_planes_to_pixels`, from pixel `start` on.
struct PlaneRun<'a> {
    planes: &'a [f32],
    pixels: usize,
    classes: usize,
    start: usize,
}

impl PlaneRun<'_> {
    /// Class `c`'s scores of this run's pixels (`n` of them).
    #[inline(always)]
    fn plane(&self, c: usize, n: usize) -> &[f32] {
        let at = c * self.pixels + self.start;
        &self.planes[at..at + n]
    }

    /// Writes the run's pixels into `out` (interleaved) and their classes into `labels`.
    /// Every loop runs along the pixels of one plane, without branches, so that it
    /// vectorises: first each pixel's largest score, then the first class that reaches
    /// it (the classes taken from the last to the first), then, for logits, exp(score -
    /// largest) and its sum into `scratch`, plane by plane; only the last loop writes
    /// across the planes. (A branch per class and pixel to keep the arg-max took more
    /// than half of the time when the scores are probabilities.)
    #[inline(always)]
    fn write(&self, out: &mut [f32], labels: &mut [u8], scores: Scores, scratch: &mut Vec<f32>) {
        let (n, classes) = (labels.len(), self.classes);
        let mut best = [f32::NEG_INFINITY; PIXEL_RUN];
        for c in 0..classes {
            for (b, &v) in best[..n].iter_mut().zip(self.plane(c, n)) {
                *b = if v > *b { v } else { *b };
            }
        }
        // u32, the width of the scores, so that the selects pair up lane by lane.
        let mut first = [0u32; PIXEL_RUN];
        for c in (0..classes).rev() {
            for ((f, &b), &v) in first[..n].iter_mut().zip(&best[..n]).zip(self.plane(c, n)) {
                *f = if v == b { c as u32 } else { *f };
            }
        }
        for (l, &f) in labels.iter_mut().zip(&first[..n]) {
            *l = f as u8;
        }
        match scores {
            Scores::Probabilities => {
                for c in 0..classes {
                    for (j, &v) in self.plane(c, n).iter().enumerate() {
                        out[j * classes + c] = v;
                    }
                }
            }
            Scores::Logits => {
                scratch.resize(classes * PIXEL_RUN, 0.0);
                let mut sum = [0f32; PIXEL_RUN];
                for c in 0..classes {
                    let e = &mut scratch[c * PIXEL_RUN..c * PIXEL_RUN + n];
                    for ((e, &v), &m) in e.iter_mut().zip(self.plane(c, n)).zip(&best[..n]) {
                        *e = exp_nonpositive(v - m);
                    }
                    for (s, &e) in sum[..n].iter_mut().zip(e.iter()) {
                        *s += e;
                    }
                }
                let mut inverse = [0f32; PIXEL_RUN];
                for (i, &s) in inverse[..n].iter_mut().zip(&sum[..n]) {
                    *i = 1.0 / s;
                }
                for c in 0..classes {
                    let e = &scratch[c * PIXEL_RUN..c * PIXEL_RUN + n];
                    for (j, (&e, &i)) in e.iter().zip(&inverse[..n]).enumerate() {
                        out[j * classes + c] = e * i;
                    }
                }
            }
        }
    }

    /// `write` built for AVX2 and FMA (the same arithmetic, eight lanes wide).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn write_avx2(&self, out: &mut [f32], labels: &mut [u8], scores: Scores, scratch: &mut Vec<f32>) {
        self.write(out, labels, scores, scratch)
    }
}

/// e^x for x <= 0 (a logit minus its pixel's largest), branch-free so that it
/// vectorises: 2^k times a polynomial on the remainder, within 3e-7 (a few float steps); below
/// -87 (where f32 runs out) it gives about 0. The libm call `f32::exp` compiles to took longer
/// than everything else in `class_planes_to_pixels`. k is read from the bits of the sum
/// that rounds it, not converted from float: Rust's saturating float-to-int conversion
/// took more than half of the time.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5 * 2^23 rounds to the nearest integer, which is then the low bits of the
    // sum (its exponent is fixed for any sum within 2^22 of it).
    const ROUND: f32 = 12_582_912.0;
    let x = if x > -87.0 { x } else { -87.0 }; // also NaN -> -87
    let rounded = x * LOG2_E + ROUND;
    let k = rounded - ROUND;
    let k_bits = rounded.to_bits().wrapping_sub(ROUND.to_bits()); // k as i32, in two's complement
    let r = (x - k * LN2_HI) - k * LN2_LO;
    // exp(r) on |r| <= ln(2)/2: its Taylor series up to r^7 (the rest is below 1e-8).
    let c = [1.0 / 2.0, 1.0 / 6.0, 1.0 / 24.0, 1.0 / 120.0, 1.0 / 720.0, 1.0 / 5040.0];
    let p = 1.0 + r * (1.0 + r * (c[0] + r * (c[1] + r * (c[2] + r * (c[3] + r * (c[4] + r * c[5]))))));
    p * f32::from_bits(k_bits.wrapping_add(127) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_planes_become_pixels_with_their_most_likely_class() {
        // 3 classes over 2500 pixels (more than one run), with ties and a NaN-free max.
        let (classes, pixels) = (3, 2500);
        let planes: Vec<f32> = (0..classes * pixels).map(|i| ((i * 7919) % 13) as f32).collect();
        let (probs, labels) = class_planes_to_pixels(&planes, classes, Scores::Probabilities).unwrap();
        for p in 0..pixels {
            let scores: Vec<f32> = (0..classes).map(|c| planes[c * pixels + p]).collect();
            assert_eq!(&probs[p * classes..(p + 1) * classes], &scores[..]);
            let max = scores.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(labels[p] as usize, scores.iter().position(|&s| s == max).unwrap(), "pixel {p}");
        }
        assert!(class_planes_to_pixels(&planes[..10], classes, Scores::Probabilities).is_err());
        assert!(class_planes_to_pixels(&planes, 0, Scores::Logits).is_err());
    }

    #[test]
    fn logit_planes_become_the_softmax_of_each_pixel() {
        // 21 classes over 3000 pixels, logits from -60 to 60 (and far below the rest).
        let (classes, pixels) = (21, 3000);
        let planes: Vec<f32> = (0..classes * pixels)
            .map(|i| ((i * 7919) % 1201) as f32 * 0.1 - 60.0 - (i % 97 == 0) as u8 as f32 * 1e4)
            .collect();
        let (probs, labels) = class_planes_to_pixels(&planes, classes, Scores::Logits).unwrap();
        let (_, by_scores) = class_planes_to_pixels(&planes, classes, Scores::Probabilities).unwrap();
        assert_eq!(labels, by_scores, "the softmax keeps the arg-max");
        for p in 0..pixels {
            let logits: Vec<f64> = (0..classes).map(|c| planes[c * pixels + p] as f64).collect();
            let max = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = logits.iter().map(|l| (l - max).exp()).sum();
            for c in 0..classes {
                let want = (logits[c] - max).exp() / sum;
                let got = probs[p * classes + c] as f64;
                // Rounding logit - max to f32 moves the exponent by up to 2^-24 of it.
                let tolerance = 1e-6 + 1.2e-7 * (max - logits[c]);
                assert!((got - want).abs() <= tolerance * want + 1e-37, "pixel {p} class {c}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn the_avx2_build_of_a_run_gives_the_same_bits() {
        if !has_avx2_fma() {
            return; // nothing to compare on this CPU
        }
        let (classes, pixels) = (21, 3 * PIXEL_RUN + 17);
        let planes: Vec<f32> = (0..classes * pixels).map(|i| ((i * 7919) % 1201) as f32 * 0.1 - 60.0).collect();
        for scores in [Scores::Probabilities, Scores::Logits] {
            for start in [0, 3 * PIXEL_RUN] {
                let n = PIXEL_RUN.min(pixels - start);
                let run = PlaneRun { planes: &planes, pixels, classes, start };
                let (mut out, mut labels, mut scratch) = (vec![0f32; n * classes], vec![0u8; n], Vec::new());
                run.write(&mut out, &mut labels, scores, &mut scratch);
                let (mut out2, mut labels2) = (vec![0f32; n * classes], vec![0u8; n]);
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                unsafe { run.write_avx2(&mut out2, &mut labels2, scores, &mut scratch) };
                assert_eq!(labels, labels2);
                assert!(out.iter().zip(&out2).all(|(a, b)| a.to_bits() == b.to_bits()), "{scores:?} from {start}");
            }
        }
    }

    #[test]
    fn the_fast_exponential_is_exact_to_float_precision() {
        for i in 0..=200_000 {
            let x = -(i as f32) * 0.0005; // 0 down to -100
            let (got, want) = (exp_nonpositive(x) as f64, (x as f64).exp());
            if x >= -87.0 {
                assert!((got - want).abs() <= 3e-7 * want, "exp({x}) = {got}, not {want}");
            } else {
                assert!(got <= 1.7e-38, "exp({x}) = {got}");
            }
        }
    }

    #[test]
    fn upsampled_labels_split_a_step_halfway_between_pixel_centres() {
        // Two pixels, class 0 on the left and class 1 on the right, to eight: the output
        // centres at 0.5..7.5 map to -0.375..1.375 in the input; the scores cross at 0.5.
        let planes = [1.0, 0.0, 0.0, 1.0];
        assert_eq!(upsampled_labels(&planes, 2, (1, 2), (1, 8)).unwrap(), [0, 0, 0, 0, 1, 1, 1, 1]);
        assert_eq!(upsampled_labels(&planes, 2, (1, 2), (3, 8)).unwrap()[16..], [0, 0, 0, 0, 1, 1, 1, 1]);
    }

    #[test]
    fn upsampled_labels_are_the_arg_max_of_the_bilinear_scores() {
        let (classes, h, w) = (5, 7, 9);
        let planes: Vec<f32> = (0..classes * h * w).map(|i| ((i * 7919) % 1009) as f32 * 0.01 - 5.0).collect();
        // The same size: the arg-max of each pixel, as class_planes_to_pixels gives it.
        let (_, labels) = class_planes_to_pixels(&planes, classes, Scores::Logits).unwrap();
        assert_eq!(upsampled_labels(&planes, classes, (h, w), (h, w)).unwrap(), labels);
        // Larger, by a factor that is not whole: against the interpolation in f64.
        for out in [(28, 36), (30, 37)] {
            let got = upsampled_labels(&planes, classes, (h, w), out).unwrap();
            let source = |o: usize, from: usize, to: usize| {
                let at = ((o as f64 + 0.5) * from as f64 / to as f64 - 0.5).max(0.0);
                let first = (at.floor() as usize).min(from - 1);
                (first, (first + 1).min(from - 1), at - first as f64)
            };
            let mut compared = 0;
            for y in 0..out.0 {
                let (y0, y1, wy) = source(y, h, out.0);
                for x in 0..out.1 {
                    let (x0, x1, wx) = source(x, w, out.1);
                    let mut scores: Vec<f64> = (0..classes)
                        .map(|c| {
                            let p = |yy: usize, xx: usize| planes[c * h * w + yy * w + xx] as f64;
                            let (top, bottom) =
                                (p(y0, x0) + wx * (p(y0, x1) - p(y0, x0)), p(y1, x0) + wx * (p(y1, x1) - p(y1, x0)));
                            top + wy * (bottom - top)
                        })
                        .collect();
                    let best = (0..classes).max_by(|&a, &b| scores[a].total_cmp(&scores[b]).then(b.cmp(&a))).unwrap();
                    scores.sort_by(|a, b| b.total_cmp(a));
                    if scores[0] - scores[1] > 1e-4 {
                        // (a near tie may fall either way in f32)
                        assert_eq!(got[y * out.1 + x] as usize, best, "pixel ({y}, {x}) of {out:?}");
                        compared += 1;
                    }
                }
            }
            assert!(compared > out.0 * out.1 * 9 / 10, "{compared}");
        }
    }

    #[test]
    fn upsampled_labels_refuse_planes_that_do_not_fit() {
        let planes = vec![0.0f32; 2 * 3 * 4];
        assert!(upsampled_labels(&planes, 2, (3, 4), (6, 8)).is_ok());
        for (classes, size, out) in [(2, (3, 5), (6, 8)), (0, (3, 4), (6, 8)), (2, (3, 4), (0, 8)), (2, (0, 4), (6, 8))]
        {
            assert!(upsampled_labels(&planes, classes, size, out).is_err(), "{classes} {size:?} {out:?}");
        }
    }
}
