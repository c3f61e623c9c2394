//! The Foxglove protobuf schemas an RGB-D log needs (`foxglove.RawImage`,
//! `foxglove.CompressedImage`, `foxglove.CameraCalibration`, `foxglove.FrameTransform(s)`),
//! decoded by a small protobuf wire reader into the same types as the ROS 2 messages.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::cdr::{CdrError, CdrResult};
use super::ros::{CameraInfo, CompressedImage, Header, Image, Transform};

/// One field of a protobuf message.
enum Value<'a> {
    Varint(u64),
    Fixed64(u64),
    Bytes(&'a [u8]),
    Fixed32(u32),
}

struct Fields<'a> {
    data: &'a [u8],
    pos: usize,
}

fn err(what: &str) -> CdrError {
    CdrError(format!("malformed protobuf: {what}"))
}

impl<'a> Fields<'a> {
    fn new(data: &'a [u8]) -> Self {
        Fields { data, pos: 0 }
    }

    fn varint(&mut self) -> CdrResult<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = *self.data.get(self.pos).ok_or_else(|| err("varint runs past the end"))?;
            self.pos += 1;
            v |= ((b & 0x7f) as u64) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        Err(err("varint longer than 10 bytes"))
    }

    fn take(&mut self, n: usize) -> CdrResult<&'a [u8]> {
        let end =
            self.pos.checked_add(n).filter(|&e| e <= self.data.len()).ok_or_else(|| err("field runs past the end"))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn next_field(&mut self) -> CdrResult<Option<(u64, Value<'a>)>> {
        if self.pos >= self.data.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let value = match key & 7 {
            0 => Value::Varint(self.varint()?),
            1 => Value::Fixed64(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes"))),
            2 => {
                let n = self.varint()? as usize;
                Value::Bytes(self.take(n)?)
            }
            5 => Value::Fixed32(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes"))),
            t => return Err(err(&format!("wire type {t}"))),
        };
        Ok(Some((key >> 3, value)))
    }
}

fn each<'a>(data: &'a [u8], mut f: impl FnMut(u64, Value<'a>) -> CdrResult<()>) -> CdrResult<()> {
    let mut fields = Fields::new(data);
    while let Some((number, value)) = fields.next_field()? {
        f(number, value)?;
    }
    Ok(())
}

fn bytes<'a>(v: Value<'a>, what: &str) -> CdrResult<&'a [u8]> {
    match v {
        Value::Bytes(b) => Ok(b),
        _ => Err(err(&format!("{what} is not length-delimited"))),
    }
}

fn string(v: Value, what: &str) -> CdrResult<String> {
    String::from_utf8(bytes(v, what)?.to_vec()).map_err(|_| err(&format!("{what} is not UTF-8")))
}

fn fixed32(v: Value, what: &str) -> CdrResult<u32> {
    match v {
        Value::Fixed32(x) => Ok(x),
        Value::Varint(x) => Ok(x as u32),
        _ => Err(err(&format!("{what} is not a 32-bit integer"))),
    }
}

fn double(v: Value, what: &str) -> CdrResult<f64> {
    match v {
        Value::Fixed64(x) => Ok(f64::from_bits(x)),
        _ => Err(err(&format!("{what} is not a double"))),
    }
}

/// Packed (or repeated unpacked) doubles, appended to `out`.
fn doubles(v: Value, out: &mut Vec<f64>, what: &str) -> CdrResult<()> {
    match v {
        Value::Fixed64(x) => out.push(f64::from_bits(x)),
        Value::Bytes(b) if b.len() % 8 == 0 => {
            out.extend(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))))
        }
        _ => return Err(err(&format!("{what} is not a list of doubles"))),
    }
    Ok(())
}

/// google.protobuf.Timestamp in nanoseconds.
fn timestamp(data: &[u8]) -> CdrResult<i64> {
    let (mut seconds, mut nanos) = (0i64, 0i64);
    each(data, |n, v| {
        match (n, v) {
            (1, Value::Varint(s)) => seconds = s as i64,
            (2, Value::Varint(ns)) => nanos = ns as i32 as i64,
            _ => {}
        }
        Ok(())
    })?;
    Ok(seconds * 1_000_000_000 + nanos)
}

fn vector(data: &[u8], n: usize) -> CdrResult<[f64; 4]> {
    let mut out = [0.0; 4];
    each(data, |k, v| {
        if (1..=n as u64).contains(&k) {
            out[k as usize - 1] = double(v, "vector component")?;
        }
        Ok(())
    })?;
    Ok(out)
}

pub fn raw_image(data: &[u8]) -> CdrResult<Image<'_>> {
    let mut im = Image {
        header: Header { stamp: 0, frame_id: String::new() },
        height: 0,
        width: 0,
        encoding: String::new(),
        is_bigendian: false,
        step: 0,
        data: &[],
    };
    each(data, |n, v| {
        match n {
            1 => im.header.stamp = timestamp(bytes(v, "timestamp")?)?,
            7 => im.header.frame_id = string(v, "frame_id")?,
            2 => im.width = fixed32(v, "width")?,
            3 => im.height = fixed32(v, "height")?,
            4 => im.encoding = string(v, "encoding")?,
            5 => im.step = fixed32(v, "step")?,
            6 => im.data = bytes(v, "data")?,
            _ => {}
        }
        Ok(())
    })?;
    Ok(im)
}

pub fn compressed_image(data: &[u8]) -> CdrResult<CompressedImage<'_>> {
    let mut im =
        CompressedImage { header: Header { stamp: 0, frame_id: String::new() }, format: String::new(), data: &[] };
    each(data, |n, v| {
        match n {
            1 => im.header.stamp = timestamp(bytes(v, "timestamp")?)?,
            4 => im.header.frame_id = string(v, "frame_id")?,
            2 => im.data = bytes(v, "data")?,
            3 => im.format = string(v, "format")?,
            _ => {}
        }
        Ok(())
    })?;
    Ok(im)
}

pub fn camera_calibration(data: &[u8]) -> CdrResult<CameraInfo> {
    let mut info = CameraInfo {
        header: Header { stamp: 0, frame_id: String::new() },
        height: 0,
        width: 0,
        distortion_model: String::new(),
        d: Vec::new(),
        k: [0.0; 9],
    };
    let mut k = Vec::new();
    each(data, |n, v| {
        match n {
            1 => info.header.stamp = timestamp(bytes(v, "timestamp")?)?,
            9 => info.header.frame_id = string(v, "frame_id")?,
            2 => info.width = fixed32(v, "width")?,
            3 => info.height = fixed32(v, "height")?,
            4 => info.distortion_model = string(v, "distortion_model")?,
            5 => doubles(v, &mut info.d, "D")?,
            6 => doubles(v, &mut k, "K")?,
            _ => {}
        }
        Ok(())
    })?;
    info.k = k.try_into().map_err(|k: Vec<f64>| err(&format!("K has {} values, not 9", k.len())))?;
    Ok(info)
}

pub fn frame_transform(data: &[u8]) -> CdrResult<Transform> {
    let (mut stamp, mut parent, mut child) = (0, String::new(), String::new());
    let (mut t, mut q) = ([0.0; 4], [0.0, 0.0, 0.0, 1.0]);
    each(data, |n, v| {
        match n {
            1 => stamp = timestamp(bytes(v, "timestamp")?)?,
            2 => parent = string(v, "parent_frame_id")?,
            3 => child = string(v, "child_frame_id")?,
            4 => t = vector(bytes(v, "translation")?, 3)?,
            5 => {
                q = vector(bytes(v, "rotation")?, 4)?;
                if q == [0.0; 4] {
                    q[3] = 1.0; // every component left at its default: the identity
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
    if !(quat.norm().is_finite() && (quat.norm() - 1.0).abs() < 1e-3) {
        return Err(CdrError(format!("rotation is not a unit quaternion (norm {})", quat.norm())));
    }
    Ok(Transform {
        header: Header { stamp, frame_id: parent },
        child_frame_id: child,
        transform: Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::new_normalize(quat)),
    })
}

pub fn frame_transforms(data: &[u8]) -> CdrResult<Vec<Transform>> {
    let mut out = Vec::new();
    each(data, |n, v| {
        if n == 1 {
            out.push(frame_transform(bytes(v, "transforms")?)?);
        }
        Ok(())
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_reader_refuses_truncated_and_garbage_input() {
        // width = 4 (fixed32), encoding = "rgb8", then a length that runs past the end.
        let mut m = vec![0x15, 4, 0, 0, 0, 0x22, 4, b'r', b'g', b'b', b'8'];
        let im = raw_image(&m).unwrap();
        assert_eq!((im.width, im.encoding.as_str()), (4, "rgb8"));
        m.extend([0x32, 100, 1, 2]);
        assert!(raw_image(&m).unwrap_err().0.contains("past the end"));
        assert!(raw_image(&[0xff; 12]).is_err());
        let identity = frame_transform(&[0x2a, 0]).unwrap(); // an empty rotation
        assert!(identity.transform.rotation.angle() < 1e-12);
    }
}
