//! The ROS 2 messages an RGB-D log needs, decoded from CDR: images, camera info,
//! transforms and poses. Field order follows the message definitions.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::cdr::{CdrError, CdrReader, CdrResult};

#[derive(Clone, Debug, PartialEq)]
pub struct Header {
    /// Nanoseconds since the epoch.
    pub stamp: i64,
    pub frame_id: String,
}

fn header(r: &mut CdrReader) -> CdrResult<Header> {
    let sec = r.i32("header.stamp.sec")? as i64;
    let nanosec = r.u32("header.stamp.nanosec")? as i64;
    Ok(Header { stamp: sec * 1_000_000_000 + nanosec, frame_id: r.string("header.frame_id")? })
}

/// sensor_msgs/msg/Image.
#[derive(Clone, Debug)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: bool,
    pub step: u32,
    pub data: &'a [u8],
}

pub fn image(message: &[u8]) -> CdrResult<Image<'_>> {
    let mut r = CdrReader::new(message)?;
    let header = header(&mut r)?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    let is_bigendian = r.u8("is_bigendian")? != 0;
    let step = r.u32("step")?;
    let data = r.bytes("data")?;
    Ok(Image { header, height, width, encoding, is_bigendian, step, data })
}

/// sensor_msgs/msg/CompressedImage: `format` is e.g. "jpeg", "png",
/// "bgr8; jpeg compressed bgr8" or "16UC1; compressedDepth png".
#[derive(Clone, Debug)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: String,
    pub data: &'a [u8],
}

pub fn compressed_image(message: &[u8]) -> CdrResult<CompressedImage<'_>> {
    let mut r = CdrReader::new(message)?;
    let header = header(&mut r)?;
    let format = r.string("format")?;
    Ok(CompressedImage { header, format, data: r.bytes("data")? })
}

/// sensor_msgs/msg/CameraInfo (the fields a pinhole camera needs).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
}

pub fn camera_info(message: &[u8]) -> CdrResult<CameraInfo> {
    let mut r = CdrReader::new(message)?;
    let header = header(&mut r)?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let distortion_model = r.string("distortion_model")?;
    let d = r.f64_seq("d")?;
    let k = r.f64s::<9>("k")?;
    Ok(CameraInfo { header, height, width, distortion_model, d, k })
}

fn pose(r: &mut CdrReader, what: &str) -> CdrResult<Isometry3<f64>> {
    let t = r.f64s::<3>(what)?;
    let q = r.f64s::<4>(what)?; // x, y, z, w
    let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
    let norm = quat.norm();
    if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3 && t.iter().all(|v| v.is_finite())) {
        return Err(CdrError(format!("{what}: not a rigid transform (quaternion norm {norm})")));
    }
    Ok(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::new_normalize(quat)))
}

/// geometry_msgs/msg/TransformStamped: parent frame, child frame, child-to-parent.
#[derive(Clone, Debug)]
pub struct Transform {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Isometry3<f64>,
}

/// tf2_msgs/msg/TFMessage.
pub fn tf_message(message: &[u8]) -> CdrResult<Vec<Transform>> {
    let mut r = CdrReader::new(message)?;
    let n = r.seq_len("transforms", 4)?;
    (0..n)
        .map(|_| {
            let header = header(&mut r)?;
            let child_frame_id = r.string("child_frame_id")?;
            Ok(Transform { header, child_frame_id, transform: pose(&mut r, "transform")? })
        })
        .collect()
}

/// geometry_msgs/msg/PoseStamped: the pose of `frame_id`'s child (the camera) in `frame_id`.
pub fn pose_stamped(message: &[u8]) -> CdrResult<(Header, Isometry3<f64>)> {
    let mut r = CdrReader::new(message)?;
    let header = header(&mut r)?;
    Ok((header, pose(&mut r, "pose")?))
}

/// nav_msgs/msg/Odometry: header, child frame, and the child's pose in the header frame.
pub fn odometry(message: &[u8]) -> CdrResult<Transform> {
    let mut r = CdrReader::new(message)?;
    let header = header(&mut r)?;
    let child_frame_id = r.string("child_frame_id")?;
    Ok(Transform { header, child_frame_id, transform: pose(&mut r, "pose.pose")? })
}

/// Both spellings of a ROS 2 type name: `sensor_msgs/msg/Image` and `sensor_msgs/Image`.
pub fn type_is(schema: &str, package: &str, name: &str) -> bool {
    schema == format!("{package}/msg/{name}") || schema == format!("{package}/{name}")
}
