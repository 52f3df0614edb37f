//! Camera backends (`std`): [`ImageSequenceCamera`] replays a folder of PNGs; with the `v4l`
//! feature, [`V4lCamera`] reads a UVC device (RealSense D435 / D405 colour stream) through
//! Video4Linux2; [`ResizedCamera`] brings any of them to the policy's resolution.

use std::path::{Path, PathBuf};
use std::string::{String, ToString};
use std::vec::Vec;

use crate::error::{Error, ErrorKind, ErrorType};
use crate::traits::Camera;
use crate::types::{rgb_len, FrameInfo};

/// Errors of the camera backends.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    /// Reading a file or directory failed.
    #[error("camera: cannot read {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is not a decodable image.
    #[error("camera: cannot decode {path}: {message}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// The folder holds no `.png` file.
    #[error("camera: no .png files in {0}")]
    Empty(PathBuf),
    /// A frame's size differs from the sequence's first frame.
    #[error("camera: {path} is {got:?}, the sequence is {expected:?}")]
    SizeMismatch {
        /// The file.
        path: PathBuf,
        /// `(width, height)` of the first frame.
        expected: (u32, u32),
        /// `(width, height)` of this frame.
        got: (u32, u32),
    },
    /// The caller's buffer has the wrong size.
    #[error("camera: buffer has {got} bytes, a frame needs {expected}")]
    BufferSize {
        /// `width * height * 3`.
        expected: usize,
        /// The buffer's length.
        got: usize,
    },
    /// A non-looping sequence has played all its frames.
    #[error("camera: end of the image sequence")]
    EndOfSequence,
    /// The device failed (open, format negotiation, streaming).
    #[error("camera: device {device}: {message}")]
    Device {
        /// The device path.
        device: String,
        /// What failed.
        message: String,
    },
    /// No frame arrived within the timeout.
    #[error("camera: no frame from {0} within the timeout")]
    Timeout(String),
    /// A network camera's request failed (refused, timed out, another status, a malformed
    /// answer).
    #[error("camera: {url}: {message}")]
    Http {
        /// The snapshot URL.
        url: String,
        /// The class of failure.
        kind: ErrorKind,
        /// What failed.
        message: String,
    },
    /// A frame older than the camera's maximum age (or stamped in the future by more than
    /// it) arrived: it is not used.
    #[error("camera: {url}: the frame is {age_ms:.1} ms old on arrival (at most {max_ms:.0} ms allowed): not used")]
    Stale {
        /// The snapshot URL.
        url: String,
        /// Now minus its capture time, ms (negative: stamped in the future).
        age_ms: f64,
        /// The limit, ms.
        max_ms: f64,
    },
}

impl Error for CameraError {
    fn kind(&self) -> ErrorKind {
        match self {
            CameraError::Io { .. } | CameraError::Device { .. } => ErrorKind::Disconnected,
            CameraError::Decode { .. } | CameraError::SizeMismatch { .. } => ErrorKind::Protocol,
            CameraError::Empty(_) => ErrorKind::NotReady,
            CameraError::BufferSize { .. } => ErrorKind::InvalidCommand,
            CameraError::EndOfSequence => ErrorKind::FrameDropped,
            CameraError::Timeout(_) => ErrorKind::Timeout,
            CameraError::Http { kind, .. } => *kind,
            CameraError::Stale { .. } => ErrorKind::FrameDropped,
        }
    }
}

fn check_buffer(rgb: &[u8], w: u32, h: u32) -> Result<(), CameraError> {
    let expected = rgb_len(w, h);
    if rgb.len() != expected {
        return Err(CameraError::BufferSize {
            expected,
            got: rgb.len(),
        });
    }
    Ok(())
}

/// Replays the `.png` files of a folder, in file-name order, as camera frames.
///
/// Frame `i` gets `stamp_us = i * period_us` and `seq = i`; RGBA, grey and 16-bit images
/// are converted to RGB8. Every frame must have the first frame's size.
#[derive(Debug, Clone)]
pub struct ImageSequenceCamera {
    files: Vec<PathBuf>,
    next: usize,
    seq: u64,
    size: (u32, u32),
    period_us: u64,
    looping: bool,
}

fn load_rgb(path: &Path) -> Result<image::RgbImage, CameraError> {
    let bytes = std::fs::read(path).map_err(|source| CameraError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let img = image::load_from_memory(&bytes).map_err(|e| CameraError::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(img.to_rgb8())
}

impl ImageSequenceCamera {
    /// Opens `dir`, replaying at `fps` frames per second; `looping` restarts at the first
    /// frame after the last (otherwise the camera then fails with
    /// [`CameraError::EndOfSequence`]).
    ///
    /// # Errors
    /// [`CameraError::Io`] if the folder cannot be listed, [`CameraError::Empty`] if it holds
    /// no PNG, [`CameraError::Decode`] if the first one does not decode.
    pub fn open(dir: impl AsRef<Path>, fps: f64, looping: bool) -> Result<Self, CameraError> {
        let dir = dir.as_ref();
        let io = |source| CameraError::Io {
            path: dir.to_path_buf(),
            source,
        };
        let mut files = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(io)? {
            let path = entry.map_err(io)?.path();
            let is_png = path
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| e.eq_ignore_ascii_case("png"));
            if is_png && path.is_file() {
                files.push(path);
            }
        }
        files.sort();
        let first = files
            .first()
            .ok_or_else(|| CameraError::Empty(dir.to_path_buf()))?;
        let img = load_rgb(first)?;
        let period_us = if fps.is_finite() && fps > 0.0 {
            (1e6 / fps).round() as u64
        } else {
            0
        };
        Ok(Self {
            size: img.dimensions(),
            files,
            next: 0,
            seq: 0,
            period_us,
            looping,
        })
    }

    /// The files in replay order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl ErrorType for ImageSequenceCamera {
    type Error = CameraError;
}

impl Camera for ImageSequenceCamera {
    fn resolution(&mut self) -> Result<(u32, u32), CameraError> {
        Ok(self.size)
    }

    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, CameraError> {
        check_buffer(rgb, self.size.0, self.size.1)?;
        if self.next >= self.files.len() {
            if !self.looping {
                return Err(CameraError::EndOfSequence);
            }
            self.next = 0;
        }
        // Advance first: a bad file is reported once, not forever.
        let path = &self.files[self.next];
        self.next += 1;
        let img = load_rgb(path)?;
        if img.dimensions() != self.size {
            return Err(CameraError::SizeMismatch {
                path: path.clone(),
                expected: self.size,
                got: img.dimensions(),
            });
        }
        rgb.copy_from_slice(img.as_raw());
        let info = FrameInfo {
            width: self.size.0,
            height: self.size.1,
            stamp_us: self.seq.saturating_mul(self.period_us),
            seq: self.seq,
        };
        self.seq += 1;
        Ok(info)
    }
}

/// Errors of [`ResizedCamera`]: the wrapped camera's, or a wrong output buffer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ResizeError<E: core::fmt::Debug + core::fmt::Display> {
    /// The wrapped camera failed.
    #[error("{0}")]
    Camera(E),
    /// The caller's buffer has the wrong size for the output resolution.
    #[error("camera: buffer has {got} bytes, a {width}x{height} frame needs {expected}")]
    BufferSize {
        /// Output width.
        width: u32,
        /// Output height.
        height: u32,
        /// `width * height * 3`.
        expected: usize,
        /// The buffer's length.
        got: usize,
    },
    /// The wrapped camera's frame is smaller than the output.
    #[error("camera gives {got:?} frames, smaller than the requested {wanted:?}")]
    TooSmall {
        /// The wrapped camera's `(width, height)`.
        got: (u32, u32),
        /// The output `(width, height)`.
        wanted: (u32, u32),
    },
}

impl<E: Error + core::fmt::Display> Error for ResizeError<E> {
    fn kind(&self) -> ErrorKind {
        match self {
            ResizeError::Camera(e) => e.kind(),
            ResizeError::BufferSize { .. } => ErrorKind::InvalidCommand,
            ResizeError::TooSmall { .. } => ErrorKind::NotReady,
        }
    }
}

/// Delivers another camera's frames at the policy's resolution: the largest centred crop of
/// the output's aspect ratio, averaged down by area (a 640×480 RealSense frame becomes the
/// 64×64 the policy and segmenter were trained on, without aliasing the cubes away).
#[derive(Debug)]
pub struct ResizedCamera<C> {
    inner: C,
    size: (u32, u32),
    scratch: Vec<u8>,
}

impl<C: Camera> ResizedCamera<C> {
    /// Wraps `inner`, delivering `width × height` frames.
    ///
    /// # Errors
    /// [`ResizeError::TooSmall`] if `inner` delivers frames smaller than that (or of zero
    /// size), and the inner camera's error if it cannot say its resolution.
    pub fn new(mut inner: C, width: u32, height: u32) -> Result<Self, ResizeError<C::Error>>
    where
        C::Error: core::fmt::Display,
    {
        let (iw, ih) = inner.resolution().map_err(ResizeError::Camera)?;
        if width == 0 || height == 0 || iw < width || ih < height {
            return Err(ResizeError::TooSmall {
                got: (iw, ih),
                wanted: (width, height),
            });
        }
        Ok(Self {
            inner,
            size: (width, height),
            scratch: std::vec![0; rgb_len(iw, ih)],
        })
    }

    /// The wrapped camera.
    pub fn inner(&self) -> &C {
        &self.inner
    }
}

/// Centred crop of `(iw, ih)` to the aspect of `(ow, oh)`, then box-filter (area) resize.
fn crop_resize(src: &[u8], iw: usize, ih: usize, dst: &mut [u8], ow: usize, oh: usize) {
    // Crop size: as large as fits with ow:oh aspect.
    let (cw, ch) = if iw * oh >= ih * ow {
        (ih * ow / oh, ih)
    } else {
        (iw, iw * oh / ow)
    };
    let (x0, y0) = ((iw - cw) / 2, (ih - ch) / 2);
    for oy in 0..oh {
        let (sy0, sy1) = (
            y0 + oy * ch / oh,
            y0 + ((oy + 1) * ch / oh).max(oy * ch / oh + 1),
        );
        for ox in 0..ow {
            let (sx0, sx1) = (
                x0 + ox * cw / ow,
                x0 + ((ox + 1) * cw / ow).max(ox * cw / ow + 1),
            );
            let mut acc = [0u32; 3];
            for sy in sy0..sy1 {
                for sx in sx0..sx1 {
                    let p = (sy * iw + sx) * 3;
                    for c in 0..3 {
                        acc[c] += u32::from(src[p + c]);
                    }
                }
            }
            let n = ((sy1 - sy0) * (sx1 - sx0)) as u32;
            let q = (oy * ow + ox) * 3;
            for c in 0..3 {
                dst[q + c] = ((acc[c] + n / 2) / n) as u8;
            }
        }
    }
}

impl<C: Camera> ErrorType for ResizedCamera<C>
where
    C::Error: core::fmt::Display,
{
    type Error = ResizeError<C::Error>;
}

impl<C: Camera> Camera for ResizedCamera<C>
where
    C::Error: core::fmt::Display,
{
    fn resolution(&mut self) -> Result<(u32, u32), Self::Error> {
        Ok(self.size)
    }

    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, Self::Error> {
        let (w, h) = self.size;
        if rgb.len() != rgb_len(w, h) {
            return Err(ResizeError::BufferSize {
                width: w,
                height: h,
                expected: rgb_len(w, h),
                got: rgb.len(),
            });
        }
        let (iw, ih) = self.inner.resolution().map_err(ResizeError::Camera)?;
        if iw < w || ih < h {
            return Err(ResizeError::TooSmall {
                got: (iw, ih),
                wanted: (w, h),
            });
        }
        self.scratch.resize(rgb_len(iw, ih), 0);
        let info = self
            .inner
            .capture_into(&mut self.scratch)
            .map_err(ResizeError::Camera)?;
        crop_resize(
            &self.scratch,
            iw as usize,
            ih as usize,
            rgb,
            w as usize,
            h as usize,
        );
        Ok(FrameInfo {
            width: w,
            height: h,
            ..info
        })
    }
}

#[cfg(feature = "v4l")]
pub use v4l_backend::V4lCamera;

#[cfg(feature = "v4l")]
mod v4l_backend {
    use std::string::{String, ToString};
    use std::time::Instant;

    use v4l::buffer::Type;
    use v4l::io::traits::CaptureStream;
    use v4l::video::Capture;
    use v4l::FourCC;

    use super::{check_buffer, CameraError};
    use crate::error::ErrorType;
    use crate::traits::Camera;
    use crate::types::FrameInfo;

    /// A UVC camera through V4L2, asking for packed `YUYV` (what the RealSense D435 / D405
    /// colour node offers without librealsense) or `RGB3`, converted to RGB8.
    ///
    /// A RealSense exposes several `/dev/video*` nodes (depth, IR, colour, metadata); pick the
    /// colour one with `v4l2-ctl --list-devices` / `v4l2-ctl -d /dev/videoN --list-formats`.
    pub struct V4lCamera {
        device: String,
        stream: v4l::io::mmap::Stream<'static>,
        size: (u32, u32),
        fourcc: FourCC,
        origin: Instant,
        seq: u64,
    }

    impl core::fmt::Debug for V4lCamera {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            f.debug_struct("V4lCamera")
                .field("device", &self.device)
                .field("size", &self.size)
                .field("fourcc", &self.fourcc.str().unwrap_or("?"))
                .finish()
        }
    }

    impl V4lCamera {
        /// Opens `device` (e.g. `/dev/video4`) at `(width, height)` and `fps`.
        ///
        /// # Errors
        /// [`CameraError::Device`] if the device cannot be opened or does not accept `YUYV` /
        /// `RGB3` at that size.
        pub fn open(device: &str, width: u32, height: u32, fps: u32) -> Result<Self, CameraError> {
            let err = |m: String| CameraError::Device {
                device: device.to_string(),
                message: m,
            };
            let dev = v4l::Device::with_path(device).map_err(|e| err(e.to_string()))?;
            let mut fmt = dev.format().map_err(|e| err(e.to_string()))?;
            fmt.width = width;
            fmt.height = height;
            fmt.fourcc = FourCC::new(b"YUYV");
            let mut fmt = dev.set_format(&fmt).map_err(|e| err(e.to_string()))?;
            if fmt.fourcc != FourCC::new(b"YUYV") {
                fmt.fourcc = FourCC::new(b"RGB3");
                fmt = dev.set_format(&fmt).map_err(|e| err(e.to_string()))?;
            }
            if fmt.fourcc != FourCC::new(b"YUYV") && fmt.fourcc != FourCC::new(b"RGB3") {
                return Err(err(format!(
                    "device offers {} only; need YUYV or RGB3",
                    fmt.fourcc
                )));
            }
            if (fmt.width, fmt.height) != (width, height) {
                return Err(err(format!(
                    "device chose {}x{} instead of {width}x{height}",
                    fmt.width, fmt.height
                )));
            }
            if fps > 0 {
                let params = v4l::video::capture::Parameters::with_fps(fps);
                dev.set_params(&params).map_err(|e| err(e.to_string()))?;
            }
            let stream = v4l::io::mmap::Stream::with_buffers(&dev, Type::VideoCapture, 4)
                .map_err(|e| err(e.to_string()))?;
            Ok(Self {
                device: device.to_string(),
                stream,
                size: (fmt.width, fmt.height),
                fourcc: fmt.fourcc,
                origin: Instant::now(),
                seq: 0,
            })
        }
    }

    fn clamp_u8(v: i32) -> u8 {
        v.clamp(0, 255) as u8
    }

    /// Converts packed YUYV (BT.601, limited range) to RGB8.
    pub(crate) fn yuyv_to_rgb(yuyv: &[u8], rgb: &mut [u8]) {
        for (src, dst) in yuyv.chunks_exact(4).zip(rgb.chunks_exact_mut(6)) {
            let (y0, u, y1, v) = (
                i32::from(src[0]),
                i32::from(src[1]) - 128,
                i32::from(src[2]),
                i32::from(src[3]) - 128,
            );
            for (k, y) in [y0, y1].into_iter().enumerate() {
                let c = 298 * (y - 16);
                dst[3 * k] = clamp_u8((c + 409 * v + 128) >> 8);
                dst[3 * k + 1] = clamp_u8((c - 100 * u - 208 * v + 128) >> 8);
                dst[3 * k + 2] = clamp_u8((c + 516 * u + 128) >> 8);
            }
        }
    }

    impl ErrorType for V4lCamera {
        type Error = CameraError;
    }

    impl Camera for V4lCamera {
        fn resolution(&mut self) -> Result<(u32, u32), CameraError> {
            Ok(self.size)
        }

        fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, CameraError> {
            check_buffer(rgb, self.size.0, self.size.1)?;
            let (buf, _meta) = self.stream.next().map_err(|e| CameraError::Device {
                device: self.device.clone(),
                message: e.to_string(),
            })?;
            let stamp_us = u64::try_from(self.origin.elapsed().as_micros()).unwrap_or(u64::MAX);
            let pixels = (self.size.0 * self.size.1) as usize;
            if self.fourcc == FourCC::new(b"YUYV") {
                if buf.len() < pixels * 2 {
                    return Err(CameraError::Device {
                        device: self.device.clone(),
                        message: format!("short YUYV buffer: {} bytes", buf.len()),
                    });
                }
                yuyv_to_rgb(&buf[..pixels * 2], rgb);
            } else {
                if buf.len() < pixels * 3 {
                    return Err(CameraError::Device {
                        device: self.device.clone(),
                        message: format!("short RGB3 buffer: {} bytes", buf.len()),
                    });
                }
                rgb.copy_from_slice(&buf[..pixels * 3]);
            }
            let info = FrameInfo {
                width: self.size.0,
                height: self.size.1,
                stamp_us,
                seq: self.seq,
            };
            self.seq += 1;
            Ok(info)
        }
    }

    #[cfg(test)]
    mod tests {
        #[test]
        fn yuyv_grey_and_white() {
            let mut rgb = [0u8; 6];
            super::yuyv_to_rgb(&[16, 128, 235, 128], &mut rgb);
            assert_eq!(rgb, [0, 0, 0, 255, 255, 255]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(dir: &Path, name: &str, w: u32, h: u32, v: u8) {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([v, v.wrapping_add(1), 3]));
        img.save(dir.join(name)).unwrap();
    }

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("docir-robot-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn replays_in_name_order_and_loops() {
        let d = tmpdir("seq");
        write_png(&d, "b.png", 4, 3, 20);
        write_png(&d, "a.png", 4, 3, 10);
        std::fs::write(d.join("notes.txt"), b"ignored").unwrap();
        let mut cam = ImageSequenceCamera::open(&d, 20.0, true).unwrap();
        assert_eq!(cam.resolution().unwrap(), (4, 3));
        let f0 = cam.capture().unwrap();
        assert_eq!(&f0.rgb[..3], &[10, 11, 3]);
        assert_eq!((f0.info.seq, f0.info.stamp_us), (0, 0));
        let f1 = cam.capture().unwrap();
        assert_eq!(f1.rgb[0], 20);
        assert_eq!(f1.info.stamp_us, 50_000);
        let f2 = cam.capture().unwrap();
        assert_eq!((f2.rgb[0], f2.info.seq), (10, 2));
        let mut small = [0u8; 5];
        assert!(matches!(
            cam.capture_into(&mut small),
            Err(CameraError::BufferSize { .. })
        ));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn resized_camera_crops_the_centre_and_averages_by_area() {
        let d = tmpdir("resize");
        // 8x4 frame: left quarter and right quarter are cropped away (aspect 1:1 → 4x4 crop),
        // the centre 4x4 holds 2x2 blocks of 0 / 100 / 200 / 40 (+ rounding).
        let mut img = image::RgbImage::from_pixel(8, 4, image::Rgb([255, 255, 255]));
        for y in 0..4u32 {
            for x in 2..6u32 {
                let v = match (x < 4, y < 2) {
                    (true, true) => 0,
                    (false, true) => 100,
                    (true, false) => 200,
                    (false, false) => {
                        if (x + y) % 2 == 0 {
                            40
                        } else {
                            41
                        }
                    }
                };
                img.put_pixel(x, y, image::Rgb([v, v, v]));
            }
        }
        img.save(d.join("0.png")).unwrap();
        let seq = ImageSequenceCamera::open(&d, 20.0, true).unwrap();
        let mut cam = ResizedCamera::new(seq, 2, 2).unwrap();
        assert_eq!(cam.resolution().unwrap(), (2, 2));
        let f = cam.capture().unwrap();
        assert_eq!((f.info.width, f.info.height, f.info.seq), (2, 2, 0));
        assert_eq!(
            f.rgb,
            std::vec![0, 0, 0, 100, 100, 100, 200, 200, 200, 41, 41, 41]
        );
        let mut wrong = [0u8; 11];
        let e = cam.capture_into(&mut wrong).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::InvalidCommand);
        let seq = ImageSequenceCamera::open(&d, 20.0, true).unwrap();
        let e = ResizedCamera::new(seq, 16, 16).unwrap_err();
        assert!(
            matches!(e, ResizeError::TooSmall { got: (8, 4), .. }),
            "{e}"
        );
        // The inner camera's errors keep their kind.
        let seq = ImageSequenceCamera::open(&d, 20.0, false).unwrap();
        let mut once = ResizedCamera::new(seq, 4, 4).unwrap();
        once.capture().unwrap();
        assert_eq!(once.capture().unwrap_err().kind(), ErrorKind::FrameDropped);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn ends_mismatches_and_empty_dirs_are_errors() {
        let d = tmpdir("seq-err");
        assert!(matches!(
            ImageSequenceCamera::open(&d, 20.0, false),
            Err(CameraError::Empty(_))
        ));
        write_png(&d, "0.png", 2, 2, 1);
        write_png(&d, "1.png", 3, 2, 1);
        let mut cam = ImageSequenceCamera::open(&d, 20.0, true).unwrap();
        cam.capture().unwrap();
        let e = cam.capture().unwrap_err();
        assert!(matches!(e, CameraError::SizeMismatch { .. }), "{e}");
        std::fs::write(d.join("1.png"), b"not a png").unwrap();
        cam.capture().unwrap();
        let e = cam.capture().unwrap_err();
        assert!(matches!(e, CameraError::Decode { .. }), "{e}");
        assert_eq!(e.kind(), ErrorKind::Protocol);
        std::fs::remove_file(d.join("1.png")).unwrap();
        cam.capture().unwrap();
        let e = cam.capture().unwrap_err();
        assert!(matches!(e, CameraError::Io { .. }), "{e}");
        let mut once = ImageSequenceCamera::open(&d, 20.0, false).unwrap();
        once.capture().unwrap();
        assert!(matches!(once.capture(), Err(CameraError::EndOfSequence)));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
