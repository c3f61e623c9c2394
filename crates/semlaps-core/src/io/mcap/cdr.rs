//! A small, safe reader of OMG CDR (XCDR1, as ROS 2 writes it): the 4-byte
//! encapsulation header picks the byte order, and every primitive is aligned to its
//! size, counted from the end of that header. Every read is bounds-checked.

use std::fmt;

/// Why a message could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError(pub String);

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

pub type CdrResult<T> = std::result::Result<T, CdrError>;

pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// A reader after the encapsulation header of `message`.
    pub fn new(message: &'a [u8]) -> CdrResult<Self> {
        if message.len() < 4 {
            return Err(CdrError(format!("{} bytes: too short for a CDR message", message.len())));
        }
        let little = match message[1] {
            0 | 2 => false,
            1 | 3 => true,
            k => return Err(CdrError(format!("unknown CDR encapsulation kind {k}"))),
        };
        Ok(CdrReader { data: &message[4..], pos: 0, little })
    }

    fn take(&mut self, n: usize, what: &str) -> CdrResult<&'a [u8]> {
        let end =
            self.pos.checked_add(n).filter(|&e| e <= self.data.len()).ok_or_else(|| {
                CdrError(format!("message ends inside {what} (needs {n} bytes at offset {})", self.pos))
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.div_ceil(n) * n;
    }

    fn fixed<const N: usize>(&mut self, what: &str) -> CdrResult<[u8; N]> {
        self.align(N);
        let mut b: [u8; N] = self.take(N, what)?.try_into().expect("length checked");
        if self.little != cfg!(target_endian = "little") {
            b.reverse();
        }
        Ok(b)
    }

    pub fn u8(&mut self, what: &str) -> CdrResult<u8> {
        Ok(self.take(1, what)?[0])
    }

    pub fn u32(&mut self, what: &str) -> CdrResult<u32> {
        Ok(u32::from_ne_bytes(self.fixed(what)?))
    }

    pub fn i32(&mut self, what: &str) -> CdrResult<i32> {
        Ok(i32::from_ne_bytes(self.fixed(what)?))
    }

    pub fn f64(&mut self, what: &str) -> CdrResult<f64> {
        Ok(f64::from_ne_bytes(self.fixed(what)?))
    }

    pub fn f64s<const N: usize>(&mut self, what: &str) -> CdrResult<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }

    /// A sequence length, checked against what is left (each element at least `min_size` bytes).
    pub fn seq_len(&mut self, what: &str, min_size: usize) -> CdrResult<usize> {
        let n = self.u32(what)? as usize;
        if n.saturating_mul(min_size) > self.data.len() - self.pos {
            return Err(CdrError(format!("{what}: length {n} runs past the end of the message")));
        }
        Ok(n)
    }

    pub fn string(&mut self, what: &str) -> CdrResult<String> {
        let n = self.seq_len(what, 1)?;
        let bytes = self.take(n, what)?;
        let text = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        String::from_utf8(text.to_vec()).map_err(|_| CdrError(format!("{what}: not UTF-8")))
    }

    pub fn bytes(&mut self, what: &str) -> CdrResult<&'a [u8]> {
        let n = self.seq_len(what, 1)?;
        self.take(n, what)
    }

    pub fn f64_seq(&mut self, what: &str) -> CdrResult<Vec<f64>> {
        let n = self.seq_len(what, 8)?;
        (0..n).map(|_| self.f64(what)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_aligned_little_and_big_endian_values() {
        // u8 1, pad 3, u32 7, f64 0.5, string "ab"
        let mut le = vec![0, 1, 0, 0, 1, 0, 0, 0, 7, 0, 0, 0];
        le.extend(0.5f64.to_le_bytes());
        le.extend([3, 0, 0, 0, b'a', b'b', 0]);
        let mut r = CdrReader::new(&le).unwrap();
        assert_eq!((r.u8("a").unwrap(), r.u32("b").unwrap(), r.f64("c").unwrap()), (1, 7, 0.5));
        assert_eq!(r.string("d").unwrap(), "ab");
        let mut be = vec![0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 7];
        be.extend(0.5f64.to_be_bytes());
        let mut r = CdrReader::new(&be).unwrap();
        assert_eq!((r.u8("a").unwrap(), r.u32("b").unwrap(), r.f64("c").unwrap()), (1, 7, 0.5));
        // Truncated and absurd lengths are errors, not panics.
        assert!(CdrReader::new(&le[..10]).unwrap().f64("x").is_err());
        let huge = [0, 1, 0, 0, 255, 255, 255, 255];
        assert!(CdrReader::new(&huge).unwrap().bytes("data").unwrap_err().0.contains("past the end"));
        assert!(CdrReader::new(&[0, 9, 0, 0]).is_err() && CdrReader::new(&[0]).is_err());
    }
}
