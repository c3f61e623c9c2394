//! A small transform tree over a whole log (`/tf` and `/tf_static`): static edges, and
//! timed edges interpolated between their neighbouring samples (linear translation,
//! spherical rotation), composed into the pose of one frame in another at any time.

use nalgebra::Isometry3;
use rustc_hash::FxHashMap;

use super::ros::Transform;

type Iso = Isometry3<f64>;

#[derive(Default)]
pub struct TransformTree {
    /// child -> (parent, child-to-parent)
    statics: FxHashMap<String, (String, Iso)>,
    /// child -> (parent, samples sorted by time)
    timed: FxHashMap<String, (String, Vec<(i64, Iso)>)>,
    /// How far outside its samples a timed edge may be used (held at the nearest one).
    pub slack_ns: i64,
}

impl TransformTree {
    pub fn new(slack_ns: i64) -> Self {
        TransformTree { slack_ns, ..Default::default() }
    }

    pub fn is_empty(&self) -> bool {
        self.statics.is_empty() && self.timed.is_empty()
    }

    pub fn add(&mut self, t: &Transform, is_static: bool) {
        let parent = t.header.frame_id.trim_start_matches('/').to_string();
        let child = t.child_frame_id.trim_start_matches('/').to_string();
        if is_static {
            self.statics.insert(child, (parent, t.transform));
        } else {
            let entry = self.timed.entry(child).or_insert_with(|| (parent.clone(), Vec::new()));
            entry.0 = parent;
            entry.1.push((t.header.stamp, t.transform));
        }
    }

    /// Sorts the samples; call once after the last `add`.
    pub fn finish(&mut self) {
        for (_, samples) in self.timed.values_mut() {
            samples.sort_by_key(|s| s.0);
            samples.dedup_by_key(|s| s.0);
        }
    }

    fn edge(&self, child: &str, time: i64) -> Option<std::result::Result<(&str, Iso), String>> {
        if let Some((parent, iso)) = self.statics.get(child) {
            return Some(Ok((parent, *iso)));
        }
        let (parent, samples) = self.timed.get(child)?;
        if samples.len() == 1 {
            return Some(Ok((parent, samples[0].1))); // sent once: a fixed mount
        }
        let i = samples.partition_point(|s| s.0 <= time);
        let at = |j: usize| Ok((parent.as_str(), samples[j].1));
        Some(if i == 0 {
            if samples[0].0 - time <= self.slack_ns {
                at(0)
            } else {
                Err(format!("{parent} -> {child} is not known before {} ns", samples[0].0))
            }
        } else if i == samples.len() {
            if time - samples[i - 1].0 <= self.slack_ns {
                at(i - 1)
            } else {
                Err(format!("{parent} -> {child} is not known after {} ns", samples[i - 1].0))
            }
        } else {
            let (t0, a) = samples[i - 1];
            let (t1, b) = samples[i];
            let s = (time - t0) as f64 / (t1 - t0) as f64;
            let translation = a.translation.vector.lerp(&b.translation.vector, s);
            let rotation = a.rotation.slerp(&b.rotation, s);
            Ok((parent.as_str(), Iso::from_parts(translation.into(), rotation)))
        })
    }

    /// The frame's ancestors, itself first, with each one's pose in the last (the root).
    fn chain(&self, frame: &str, time: i64) -> std::result::Result<Vec<(String, Iso)>, String> {
        let mut out = vec![(frame.to_string(), Iso::identity())];
        let mut current = frame.to_string();
        let mut to_current = Iso::identity(); // pose of `frame` in `current`
        while let Some(edge) = self.edge(&current, time) {
            let (parent, iso) = edge?;
            to_current = iso * to_current;
            current = parent.to_string();
            if out.iter().any(|(f, _)| *f == current) || out.len() > 64 {
                return Err(format!("the transform tree has a loop through {current}"));
            }
            out.push((current.clone(), to_current));
        }
        // Re-express: each entry's pose of `frame` in that ancestor.
        Ok(out)
    }

    /// The root frame above `frame` (itself if it has no parent).
    pub fn root(&self, frame: &str, time: i64) -> std::result::Result<String, String> {
        Ok(self.chain(frame, time)?.last().expect("non-empty").0.clone())
    }

    /// The pose of `source` in `target` at `time` (source-to-target).
    pub fn lookup(&self, target: &str, source: &str, time: i64) -> std::result::Result<Iso, String> {
        let (target, source) = (target.trim_start_matches('/'), source.trim_start_matches('/'));
        let up_source = self.chain(source, time)?;
        let up_target = self.chain(target, time)?;
        for (frame, source_in_frame) in &up_source {
            if let Some((_, target_in_frame)) = up_target.iter().find(|(f, _)| f == frame) {
                return Ok(target_in_frame.inverse() * source_in_frame);
            }
        }
        Err(format!("no transform between {target} and {source} (they are in different trees)"))
    }
}

#[cfg(test)]
mod tests {
    use super::super::ros::Header;
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn tf(parent: &str, child: &str, t: i64, x: f64, yaw: f64) -> Transform {
        Transform {
            header: Header { stamp: t, frame_id: parent.into() },
            child_frame_id: child.into(),
            transform: Iso::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            ),
        }
    }

    #[test]
    fn composes_a_moving_base_with_a_static_mount_and_interpolates() {
        let mut tree = TransformTree::new(10);
        tree.add(&tf("odom", "base", 0, 0.0, 0.0), false);
        tree.add(&tf("odom", "base", 100, 2.0, 1.0), false);
        tree.add(&tf("base", "camera", 0, 0.5, 0.0), true);
        tree.finish();
        // Half-way: base at x = 1 turned by 0.5 rad; the camera 0.5 m ahead of it.
        let p = tree.lookup("odom", "/camera", 50).unwrap();
        let expect = Iso::from_parts(
            Translation3::new(1.0 + 0.5 * 0.5f64.cos(), 0.5 * 0.5f64.sin(), 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.5),
        );
        assert!((p.to_homogeneous() - expect.to_homogeneous()).abs().max() < 1e-12);
        // The inverse lookup, the root, and the limits of the samples.
        let q = tree.lookup("camera", "odom", 50).unwrap();
        assert!((q * p).translation.vector.norm() < 1e-12);
        assert_eq!(tree.root("camera", 0).unwrap(), "odom");
        assert!(tree.lookup("odom", "camera", 105).is_ok() && tree.lookup("odom", "camera", 200).is_err());
        assert!(tree.lookup("odom", "elsewhere", 50).unwrap_err().contains("different trees"));
    }
}
