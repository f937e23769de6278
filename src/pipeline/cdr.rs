//! A small CDR (OMG XCDR1, ROS 2's default serialization) reader and writer for the messages
//! travpro reads and writes: `sensor_msgs/msg/Image` and `CompressedImage` (read and written),
//! `CameraInfo` and `tf2_msgs/msg/TFMessage` (read), `nav_msgs/msg/OccupancyGrid` (written).
//! No ROS install is needed. Layout: a 4-byte encapsulation header (`00 01` little-endian, `00 00`
//! big-endian, two option bytes), then the fields, each aligned to its own size relative to the
//! end of that header; a string is a u32 length that counts its NUL, the bytes and the NUL; a
//! `uint8[]` is a u32 count and the bytes; a float64 is aligned to 8; a fixed array `float64[9]`
//! has no count.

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

    /// A float64, aligned to 8 bytes (XCDR1).
    pub fn f64(&mut self, what: &str) -> Result<f64> {
        self.align(8);
        let b: [u8; 8] = self.take(8, what)?.try_into().expect("8 bytes");
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    /// A fixed-size `float64[N]` (no count on the wire).
    pub fn f64_array<const N: usize>(&mut self, what: &str) -> Result<[f64; N]> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }

    /// A `float64[]` sequence: a u32 count, then the values (the count bounded by the bytes left).
    pub fn f64_seq(&mut self, what: &str) -> Result<Vec<f64>> {
        let n = self.u32(what)? as usize;
        if n > (self.buf.len() - self.pos.min(self.buf.len())) / 8 {
            bail!("CDR {what}: a count of {n} float64 values, more than the message holds");
        }
        (0..n).map(|_| self.f64(what)).collect()
    }

    /// A sequence count (u32) bounded by the bytes left at `min_size` bytes an element.
    pub fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let n = self.u32(what)? as usize;
        if n.saturating_mul(min_size) > self.buf.len() - self.pos.min(self.buf.len()) {
            bail!("CDR {what}: a count of {n}, more than the message holds");
        }
        Ok(n)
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

/// `sensor_msgs/msg/CameraInfo`, the fields a projection needs (binning and ROI are read past).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraInfoMsg {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
}

/// Decodes a `sensor_msgs/msg/CameraInfo`.
pub fn camera_info(msg: &[u8]) -> Result<CameraInfoMsg> {
    let mut r = Reader::new(msg)?;
    Ok(CameraInfoMsg {
        header: r.header()?,
        height: r.u32("height")?,
        width: r.u32("width")?,
        distortion_model: r.string("distortion_model")?,
        d: r.f64_seq("d")?,
        k: r.f64_array("k")?,
        r: r.f64_array("r")?,
        p: r.f64_array("p")?,
    })
}

/// One `geometry_msgs/msg/TransformStamped`: the pose of `child` in `parent`.
#[derive(Clone, Debug, PartialEq)]
pub struct Transform {
    pub parent: String,
    pub child: String,
    pub translation: [f64; 3],
    /// x y z w
    pub rotation: [f64; 4],
}

/// Decodes a `tf2_msgs/msg/TFMessage` (`/tf_static`).
pub fn tf_message(msg: &[u8]) -> Result<Vec<Transform>> {
    let mut r = Reader::new(msg)?;
    // a TransformStamped is at least 4 + 4 + 4 + 4 + 56 bytes
    let n = r.count("transforms", 72)?;
    (0..n)
        .map(|_| {
            let header = r.header()?;
            Ok(Transform {
                parent: header.frame_id,
                child: r.string("child_frame_id")?,
                translation: r.f64_array("transform.translation")?,
                rotation: r.f64_array("transform.rotation")?,
            })
        })
        .collect()
}

/// `nav_msgs/msg/OccupancyGrid`: the grid's cell size, size and origin (the pose of cell (0, 0)'s
/// corner; orientation x y z w) and its row-major int8 data.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyGrid<'a> {
    pub header: Header,
    pub map_load_time: (i32, u32),
    pub resolution: f32,
    pub width: u32,
    pub height: u32,
    pub origin_position: [f64; 3],
    pub origin_orientation: [f64; 4],
    pub data: &'a [i8],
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
    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    /// A fixed-size float64 array (no count).
    pub fn f64_array(&mut self, v: &[f64]) -> &mut Self {
        for &x in v {
            self.f64(x);
        }
        self
    }
    /// A `float64[]` sequence.
    pub fn f64_seq(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32).f64_array(v)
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

/// A `nav_msgs/msg/OccupancyGrid` message.
pub fn write_occupancy_grid(g: &OccupancyGrid<'_>) -> Vec<u8> {
    let data: &[u8] = bytemuck::cast_slice(g.data);
    Writer::default()
        .header(&g.header)
        .u32(g.map_load_time.0 as u32)
        .u32(g.map_load_time.1)
        .f32(g.resolution)
        .u32(g.width)
        .u32(g.height)
        .f64_array(&g.origin_position)
        .f64_array(&g.origin_orientation)
        .bytes(data)
        .finish()
}

/// A `sensor_msgs/msg/CameraInfo` message (binning 0, an empty ROI), for tests and tools.
pub fn write_camera_info(c: &CameraInfoMsg) -> Vec<u8> {
    Writer::default()
        .header(&c.header)
        .u32(c.height)
        .u32(c.width)
        .string(&c.distortion_model)
        .f64_seq(&c.d)
        .f64_array(&c.k)
        .f64_array(&c.r)
        .f64_array(&c.p)
        .u32(0)
        .u32(0)
        .u32(0)
        .u32(0)
        .u32(0)
        .u32(0)
        .u8(0)
        .finish()
}

/// A `tf2_msgs/msg/TFMessage` message (stamps 0), for tests and tools.
pub fn write_tf_message(transforms: &[Transform]) -> Vec<u8> {
    let mut w = Writer::default();
    w.u32(transforms.len() as u32);
    for t in transforms {
        w.header(&Header {
            sec: 0,
            nanosec: 0,
            frame_id: t.parent.clone(),
        })
        .string(&t.child)
        .f64_array(&t.translation)
        .f64_array(&t.rotation);
    }
    w.finish()
}

pub const OCCUPANCY_GRID_SCHEMA: &str = "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n================================================================================\nMSG: nav_msgs/MapMetaData\nbuiltin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\ngeometry_msgs/Pose origin\n================================================================================\nMSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n================================================================================\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n================================================================================\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n";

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
