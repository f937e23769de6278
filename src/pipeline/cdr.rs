//! A small CDR (OMG XCDR1, ROS 2's default serialization) reader and writer for the two message
//! types travpro reads and writes: `sensor_msgs/msg/Image` and `sensor_msgs/msg/CompressedImage`.
//! No ROS install is needed. Layout: a 4-byte encapsulation header (`00 01` little-endian, `00 00`
//! big-endian, two option bytes), then the fields, each aligned to its own size relative to the
//! end of that header; a string is a u32 length that counts its NUL, the bytes and the NUL; a
//! `uint8[]` is a u32 count and the bytes.

use anyhow::{bail, Result};

/// `std_msgs/Header`: the stamp (builtin_interfaces/Time) and the frame id.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Header {
    pub sec: i32,
    pub nanosec: u32,
    pub frame_id: String,
}

impl Header {
    /// The stamp in nanoseconds since the epoch (negative before it).
    pub fn stamp_ns(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

/// `sensor_msgs/msg/Image`, its pixel bytes borrowed from the message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: &'a [u8],
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: String,
    pub data: &'a [u8],
}

/// Reads CDR fields in order; every read is bounds-checked (a short message is an error, never a
/// panic or an allocation sized by the message).
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Reader<'a> {
    pub fn new(msg: &'a [u8]) -> Result<Reader<'a>> {
        if msg.len() < 4 {
            bail!(
                "CDR message of {} bytes: shorter than its 4-byte header",
                msg.len()
            );
        }
        let little = match (msg[0], msg[1]) {
            (0, 1) => true,
            (0, 0) => false,
            (a, b) => {
                bail!("CDR encapsulation {a:#04x} {b:#04x}: expected plain CDR (00 00 or 00 01)")
            }
        };
        Ok(Reader {
            buf: &msg[4..],
            pos: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(end) => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => bail!(
                "CDR message ends inside {what} ({n} bytes at offset {}, {} bytes left)",
                self.pos + 4,
                self.buf.len() - self.pos.min(self.buf.len())
            ),
        }
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.div_ceil(n) * n;
    }

    pub fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }

    pub fn u32(&mut self, what: &str) -> Result<u32> {
        self.align(4);
        let b: [u8; 4] = self.take(4, what)?.try_into().expect("4 bytes");
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    pub fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(self.u32(what)? as i32)
    }

    pub fn bytes(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }

    pub fn string(&mut self, what: &str) -> Result<String> {
        let b = self.bytes(what)?;
        // the length counts a terminating NUL; tolerate writers that leave it out
        let b = b.strip_suffix(&[0]).unwrap_or(b);
        match std::str::from_utf8(b) {
            Ok(s) => Ok(s.to_string()),
            Err(_) => bail!("CDR {what}: not UTF-8"),
        }
    }

    pub fn header(&mut self) -> Result<Header> {
        Ok(Header {
            sec: self.i32("header.stamp.sec")?,
            nanosec: self.u32("header.stamp.nanosec")?,
            frame_id: self.string("header.frame_id")?,
        })
    }
}

/// Decodes a `sensor_msgs/msg/Image`.
pub fn image(msg: &[u8]) -> Result<Image<'_>> {
    let mut r = Reader::new(msg)?;
    Ok(Image {
        header: r.header()?,
        height: r.u32("height")?,
        width: r.u32("width")?,
        encoding: r.string("encoding")?,
        is_bigendian: r.u8("is_bigendian")?,
        step: r.u32("step")?,
        data: r.bytes("data")?,
    })
}

/// Decodes a `sensor_msgs/msg/CompressedImage`.
pub fn compressed_image(msg: &[u8]) -> Result<CompressedImage<'_>> {
    let mut r = Reader::new(msg)?;
    Ok(CompressedImage {
        header: r.header()?,
        format: r.string("format")?,
        data: r.bytes("data")?,
    })
}

/// Writes little-endian CDR.
pub struct Writer {
    buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Writer {
            buf: vec![0, 1, 0, 0],
        }
    }
}

impl Writer {
    fn align(&mut self, n: usize) {
        let body = self.buf.len() - 4;
        self.buf.resize(4 + body.div_ceil(n) * n, 0);
    }
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
        self
    }
    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }
    pub fn header(&mut self, h: &Header) -> &mut Self {
        self.u32(h.sec as u32).u32(h.nanosec).string(&h.frame_id)
    }
    pub fn finish(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }
}

/// A `sensor_msgs/msg/Image` message.
pub fn write_image(img: &Image<'_>) -> Vec<u8> {
    Writer::default()
        .header(&img.header)
        .u32(img.height)
        .u32(img.width)
        .string(&img.encoding)
        .u8(img.is_bigendian)
        .u32(img.step)
        .bytes(img.data)
        .finish()
}

/// A `sensor_msgs/msg/CompressedImage` message.
pub fn write_compressed_image(img: &CompressedImage<'_>) -> Vec<u8> {
    Writer::default()
        .header(&img.header)
        .string(&img.format)
        .bytes(img.data)
        .finish()
}

/// The `ros2msg` schema texts (with their dependencies, as rosbag2 writes them).
pub const IMAGE_SCHEMA: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
pub const COMPRESSED_IMAGE_SCHEMA: &str = "std_msgs/Header header\nstring format\nuint8[] data\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_round_trips_and_aligns_after_odd_strings() {
        let img = Image {
            header: Header {
                sec: -3,
                nanosec: 7,
                frame_id: "cam".into(),
            },
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: &[
                1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18,
            ],
        };
        let b = write_image(&img);
        // header 4 | sec 4 | nsec 4 | len 4 + "cam\0" 4 | height 4 | width 4 | len 4 + "rgb8\0" 5,
        // is_bigendian 1 | pad 2 | step 4 | len 4 | data 18
        assert_eq!(b.len(), 4 + 4 + 4 + 8 + 4 + 4 + 9 + 1 + 2 + 4 + 4 + 18);
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(image(&b).unwrap(), img);
        assert_eq!(img.header.stamp_ns(), -2_999_999_993);
    }

    #[test]
    fn short_or_lying_messages_are_errors() {
        let b = write_image(&Image {
            header: Header::default(),
            height: 1,
            width: 1,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 1,
            data: &[9],
        });
        for n in 0..b.len() {
            assert!(image(&b[..n]).is_err(), "{n} bytes");
        }
        let mut lying = b.clone();
        let at = lying.len() - 5; // the data count
        lying[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = image(&lying).unwrap_err().to_string();
        assert!(e.contains("data"), "{e}");
        assert!(image(&[0, 7, 0, 0]).is_err());
    }

    #[test]
    fn big_endian_reads() {
        // sec = 1, nanosec = 2, frame "" (len 1: the NUL), format "png", data [5]
        let mut b = vec![0, 0, 0, 0];
        b.extend_from_slice(&1u32.to_be_bytes());
        b.extend_from_slice(&2u32.to_be_bytes());
        b.extend_from_slice(&1u32.to_be_bytes());
        b.extend_from_slice(&[0, 0, 0, 0]); // NUL + pad
        b.extend_from_slice(&4u32.to_be_bytes());
        b.extend_from_slice(b"png\0");
        b.extend_from_slice(&1u32.to_be_bytes());
        b.push(5);
        let c = compressed_image(&b).unwrap();
        assert_eq!(
            (c.header.sec, c.header.nanosec, c.format.as_str(), c.data),
            (1, 2, "png", &[5u8][..])
        );
    }
}
