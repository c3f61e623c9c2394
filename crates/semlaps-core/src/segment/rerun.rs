//! Which segments the segment network must re-run after the segment map changed, so that
//! an incremental run equals a full one. A segment's layer-l output depends on its own and
//! its K neighbours' geometry, on its neighbour list, and on its neighbours' layer-(l-1)
//! outputs (layer 0: the input features). The runtime (`semlaps.runtime.segconv`) keeps
//! the last run's values and re-runs only these rows.

use rustc_hash::FxHashMap;

use crate::{Error, Result};

/// The network's inputs for S segments, row-major.
pub struct NetworkInputs<'a> {
    /// Stable segment ids, distinct (e.g. the segmenter's).
    pub ids: &'a [i64],
    /// (S, F) input features.
    pub features: &'a [f32],
    /// Per-layer geometry: (S, 3) centres, (S, 3) normals, (S, 9) covariances.
    pub centres: &'a [f32],
    pub normals: &'a [f32],
    pub covariances: &'a [f32],
    /// (S, K) rows of `ids`' positions, each segment's neighbours.
    pub neighbours: &'a [i64],
}

impl NetworkInputs<'_> {
    fn len(&self) -> usize {
        self.ids.len()
    }

    /// Checks the shapes for `f` features and `k` neighbours; returns S.
    fn check(&self, f: usize, k: usize, what: &str) -> Result<usize> {
        let s = self.len();
        let sizes = [
            ("features", self.features.len(), f),
            ("centres", self.centres.len(), 3),
            ("normals", self.normals.len(), 3),
            ("covariances", self.covariances.len(), 9),
            ("neighbours", self.neighbours.len(), k),
        ];
        for (name, len, width) in sizes {
            if len != s * width {
                return Err(Error::invalid(format!("{what} {name}: {len} values for {s} segments x {width}")));
            }
        }
        if let Some(bad) = self.neighbours.iter().find(|&&j| j < 0 || j as usize >= s) {
            return Err(Error::invalid(format!("{what} neighbours: index {bad} is out of range for {s} segments")));
        }
        Ok(s)
    }
}

/// What an incremental run must recompute.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Rerun {
    /// Per segment now: its row in the last run, or -1 if it is new.
    pub previous: Vec<i64>,
    /// L + 1 ascending row lists: rows[0] the segments whose input features changed,
    /// rows[l] those whose layer-l output must be recomputed.
    pub rows: Vec<Vec<i64>>,
    /// Segments with new features or geometry, or a new neighbour list.
    pub changed: usize,
}

/// The rows to re-run for `layers` layers, given the inputs of the last run (`before`;
/// empty: none) and now, with `f` features and `k` neighbours per segment. Values are
/// compared as numbers (so 0.0 equals -0.0 and NaN differs from itself).
pub fn rerun_rows(before: &NetworkInputs, now: &NetworkInputs, f: usize, k: usize, layers: usize) -> Result<Rerun> {
    let s = now.check(f, k, "current")?;
    let first_run = before.len() == 0;
    if !first_run {
        before.check(f, k, "last run's")?;
    }
    let previous = previous_rows(before.ids, now.ids)?;
    // Per row: features changed (bit 0), geometry changed (bit 1), neighbour list changed (bit 2).
    let differs = |a: &[f32], b: &[f32]| a.iter().zip(b).any(|(x, y)| x != y);
    let flags: Vec<u8> = (0..s)
        .map(|r| {
            let Ok(p) = usize::try_from(previous[r]) else { return 0b111 };
            let features = differs(row(now.features, f, r), row(before.features, f, p));
            let geometry = differs(row(now.centres, 3, r), row(before.centres, 3, p))
                || differs(row(now.normals, 3, r), row(before.normals, 3, p))
                || differs(row(now.covariances, 9, r), row(before.covariances, 9, p));
            let (mine, theirs) = (&now.neighbours[r * k..(r + 1) * k], &before.neighbours[p * k..(p + 1) * k]);
            let lists = mine.iter().zip(theirs).any(|(&a, &b)| now.ids[a as usize] != before.ids[b as usize]);
            u8::from(features) | u8::from(geometry) << 1 | u8::from(lists) << 2
        })
        .collect();
    let listed = |dirty: &[bool]| (0..s as i64).filter(|&r| dirty[r as usize]).collect::<Vec<i64>>();
    let mut dirty: Vec<bool> = flags.iter().map(|&b| b & 1 != 0).collect();
    let mut rows = vec![listed(&dirty)];
    for _ in 0..layers {
        // A neighbour whose last output or geometry changed changes this row's output.
        let reaches: Vec<bool> = dirty.iter().zip(&flags).map(|(&d, &b)| d || b & 2 != 0).collect();
        dirty = (0..s)
            .map(|r| flags[r] & 4 != 0 || now.neighbours[r * k..(r + 1) * k].iter().any(|&j| reaches[j as usize]))
            .collect();
        rows.push(listed(&dirty));
    }
    Ok(Rerun { previous, rows, changed: flags.iter().filter(|&&b| b != 0).count() })
}

/// Row `r` of a row-major array `w` wide.
fn row(v: &[f32], w: usize, r: usize) -> &[f32] {
    &v[r * w..(r + 1) * w]
}

/// For each id of `now`, its position in `before` (-1 if absent). Ids must be distinct;
/// ascending lists (as the segmenter gives them) are matched by one merge.
fn previous_rows(before: &[i64], now: &[i64]) -> Result<Vec<i64>> {
    let ascending = |ids: &[i64]| ids.windows(2).all(|w| w[0] < w[1]);
    if ascending(before) && ascending(now) {
        let mut out = Vec::with_capacity(now.len());
        let mut p = 0;
        for &id in now {
            while p < before.len() && before[p] < id {
                p += 1;
            }
            out.push(if p < before.len() && before[p] == id { p as i64 } else { -1 });
        }
        return Ok(out);
    }
    let mut at: FxHashMap<i64, i64> = FxHashMap::default();
    for (p, &id) in before.iter().enumerate() {
        if at.insert(id, p as i64).is_some() {
            return Err(Error::invalid(format!("segment id {id} appears twice in the last run")));
        }
    }
    let mut seen: FxHashMap<i64, ()> = FxHashMap::default();
    now.iter()
        .map(|&id| match seen.insert(id, ()) {
            Some(()) => Err(Error::invalid(format!("segment id {id} appears twice"))),
            None => Ok(at.get(&id).copied().unwrap_or(-1)),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Five segments on a line, each with its two nearest as neighbours (self first).
    #[derive(Default)]
    struct Owned {
        ids: Vec<i64>,
        features: Vec<f32>,
        centres: Vec<f32>,
        normals: Vec<f32>,
        covariances: Vec<f32>,
        neighbours: Vec<i64>,
    }

    impl Owned {
        fn line() -> Owned {
            let s = 5;
            Owned {
                ids: vec![10, 11, 12, 13, 14],
                features: (0..s * 2).map(|v| v as f32).collect(),
                centres: (0..s).flat_map(|i| [i as f32, 0.0, 0.0]).collect(),
                normals: (0..s).flat_map(|_| [0.0, 0.0, 1.0]).collect(),
                covariances: vec![0.5; s * 9],
                neighbours: vec![0, 1, 1, 0, 2, 1, 3, 2, 4, 3],
            }
        }

        fn view(&self) -> NetworkInputs<'_> {
            NetworkInputs {
                ids: &self.ids,
                features: &self.features,
                centres: &self.centres,
                normals: &self.normals,
                covariances: &self.covariances,
                neighbours: &self.neighbours,
            }
        }
    }

    fn rows(r: &Rerun) -> Vec<Vec<i64>> {
        r.rows.clone()
    }

    #[test]
    fn changes_spread_one_neighbour_ring_per_layer() {
        let before = Owned::line();
        // Nothing changed: nothing to re-run.
        let same = rerun_rows(&before.view(), &before.view(), 2, 2, 3).unwrap();
        assert_eq!(same.previous, vec![0, 1, 2, 3, 4]);
        assert_eq!((rows(&same), same.changed), (vec![vec![]; 4], 0));

        // The first run computes everything.
        let empty = Owned::default();
        let first = rerun_rows(&empty.view(), &before.view(), 2, 2, 2).unwrap();
        assert_eq!(rows(&first), vec![vec![0, 1, 2, 3, 4]; 3]);

        // A feature of segment 0 changed: each layer reaches one more segment along the
        // line (segment r lists r - 1).
        let mut now = Owned::line();
        now.features[1] += 1.0;
        let r = rerun_rows(&before.view(), &now.view(), 2, 2, 3).unwrap();
        assert_eq!(rows(&r), vec![vec![0], vec![0, 1], vec![0, 1, 2], vec![0, 1, 2, 3]]);
        assert_eq!(r.changed, 1);

        // Geometry of segment 3 changed: its input features did not, but every layer of
        // it and of the segment listing it (4) is recomputed.
        let mut now = Owned::line();
        now.covariances[3 * 9 + 4] = 0.25;
        let r = rerun_rows(&before.view(), &now.view(), 2, 2, 2).unwrap();
        assert_eq!(rows(&r), vec![vec![], vec![3, 4], vec![3, 4]]);

        // -0.0 equals 0.0; a NaN never equals itself.
        let mut now = Owned::line();
        now.normals[0] = -0.0;
        assert_eq!(rerun_rows(&before.view(), &now.view(), 2, 2, 1).unwrap().changed, 0);
        now.normals[0] = f32::NAN;
        assert_eq!(rerun_rows(&before.view(), &now.view(), 2, 2, 1).unwrap().changed, 1);
    }

    #[test]
    fn rows_follow_the_ids_through_new_removed_and_reordered_segments() {
        let before = Owned::line();
        // Segment 12 went away, 20 is new, and the others come in another order with the
        // same inputs; the neighbour lists name the same segments as before where they can.
        let order = [4usize, 3, 0, 1]; // ids 14, 13, 10, 11
        let mut now = Owned::default();
        for &p in &order {
            now.ids.push(before.ids[p]);
            now.features.extend(&before.features[p * 2..p * 2 + 2]);
            now.centres.extend(&before.centres[p * 3..p * 3 + 3]);
            now.normals.extend(&before.normals[p * 3..p * 3 + 3]);
            now.covariances.extend(&before.covariances[p * 9..p * 9 + 9]);
        }
        now.ids.push(20);
        now.features.extend([9.0, 9.0]);
        now.centres.extend([2.0, 0.0, 0.0]);
        now.normals.extend([0.0, 0.0, 1.0]);
        now.covariances.extend([0.5; 9]);
        // Rows now: 0 = 14, 1 = 13, 2 = 10, 3 = 11, 4 = 20 (where 12 was).
        now.neighbours = vec![0, 1, 1, 4, 2, 3, 3, 2, 4, 3];
        let r = rerun_rows(&before.view(), &now.view(), 2, 2, 2).unwrap();
        assert_eq!(r.previous, vec![4, 3, 0, 1, -1]);
        // New: 20. Lists that changed: 13 (listed 12, now 20). Layer 1 adds who lists 20
        // (13 by list, and 20 itself); layer 2 adds 14, which lists 13.
        assert_eq!(rows(&r), vec![vec![4], vec![1, 4], vec![0, 1, 4]]);
        assert_eq!(r.changed, 2);

        let mut twice = Owned::line();
        twice.ids[4] = 10;
        assert!(rerun_rows(&before.view(), &twice.view(), 2, 2, 1).unwrap_err().to_string().contains("twice"));
        let mut bad = Owned::line();
        bad.neighbours[3] = 5;
        assert!(rerun_rows(&before.view(), &bad.view(), 2, 2, 1).unwrap_err().to_string().contains("out of range"));
        assert!(rerun_rows(&before.view(), &before.view(), 3, 2, 1).unwrap_err().to_string().contains("features"));
    }
}
