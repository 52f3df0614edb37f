//! Network cameras over HTTP (feature `http`): a JPEG or PNG snapshot per GET, as IP cameras
//! and camera servers (and the MuJoCo twin in `twin/`) serve them.
//!
//! Each answer must carry the frame's capture time, `X-Capture-Time-Us` (microseconds of the
//! Unix epoch on the camera's clock), and may carry its frame counter, `X-Frame-Seq`. A frame
//! older than [`HttpCameraConfig::max_frame_age`] when it arrives is refused
//! ([`CameraError::Stale`]): the loop never acts on it. Every request has a deadline; a server
//! that is gone is [`CameraError::Http`] of kind [`Disconnected`](ErrorKind::Disconnected).

use core::time::Duration;
use std::string::{String, ToString};
use std::time::{SystemTime, UNIX_EPOCH};
use std::vec::Vec;

use crate::camera::CameraError;
use crate::error::{ErrorKind, ErrorType};
use crate::traits::Camera;
use crate::types::{rgb_len, FrameInfo};

/// The header naming when the frame was captured (µs since the Unix epoch, camera clock).
pub const CAPTURE_TIME_HEADER: &str = "X-Capture-Time-Us";
/// The header with the camera's frame counter.
pub const FRAME_SEQ_HEADER: &str = "X-Frame-Seq";
/// Largest snapshot accepted, bytes.
const MAX_BODY: u64 = 32 << 20;

/// Stale frames [`HttpCamera::connect`] skips (100 ms apart) before it gives up.
const CONNECT_STALE_RETRIES: u32 = 10;

/// Deadlines and the frame-age limit of an [`HttpCamera`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HttpCameraConfig {
    /// Deadline of one request, connection included.
    pub timeout: Duration,
    /// A frame older than this on arrival is refused.
    pub max_frame_age: Duration,
    /// The camera's clock minus this machine's, µs (0 on one host or with PTP/NTP).
    pub clock_offset_us: i64,
}

impl Default for HttpCameraConfig {
    /// 200 ms per request; frames at most 150 ms old (three periods of a 20 Hz loop).
    fn default() -> Self {
        Self {
            timeout: Duration::from_millis(200),
            max_frame_age: Duration::from_millis(150),
            clock_offset_us: 0,
        }
    }
}

/// A camera reached over HTTP: every [`Camera::capture_into`] GETs one snapshot.
#[derive(Debug)]
pub struct HttpCamera {
    url: String,
    agent: ureq::Agent,
    cfg: HttpCameraConfig,
    size: (u32, u32),
    seq: u64,
}

impl ErrorType for HttpCamera {
    type Error = CameraError;
}

fn now_unix_us() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as i64)
}

fn http_error(url: &str, e: &ureq::Error) -> CameraError {
    let kind = match e {
        ureq::Error::Timeout(_) => ErrorKind::Timeout,
        ureq::Error::Io(io) if io.kind() == std::io::ErrorKind::TimedOut => ErrorKind::Timeout,
        ureq::Error::Io(io) if io.kind() == std::io::ErrorKind::WouldBlock => ErrorKind::Timeout,
        ureq::Error::Io(_) | ureq::Error::ConnectionFailed | ureq::Error::HostNotFound => {
            ErrorKind::Disconnected
        }
        _ => ErrorKind::Protocol,
    };
    CameraError::Http {
        url: url.to_string(),
        kind,
        message: e.to_string(),
    }
}

impl HttpCamera {
    /// Connects to `url` (e.g. `http://127.0.0.1:8781/camera/base/snapshot.jpg`) and fetches
    /// one frame to learn the camera's resolution.
    ///
    /// # Errors
    /// As [`Camera::capture_into`]: the server is not there, answers with another status, the
    /// image does not decode, has no capture time, or is stale.
    pub fn connect(url: &str, cfg: HttpCameraConfig) -> Result<Self, CameraError> {
        if !url.starts_with("http://") {
            return Err(CameraError::Http {
                url: url.to_string(),
                kind: ErrorKind::InvalidCommand,
                message: "only http:// URLs are supported".to_string(),
            });
        }
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(cfg.timeout))
            .http_status_as_error(false)
            .build()
            .into();
        let mut cam = Self {
            url: url.to_string(),
            agent,
            cfg,
            size: (0, 0),
            seq: 0,
        };
        // A camera that has just started (or a loaded host) may serve a frame or two that
        // are old on arrival: give it a second to deliver a fresh one, then refuse.
        let mut stale = 0;
        let (img, _) = loop {
            match cam.fetch() {
                Err(CameraError::Stale { .. }) if stale < CONNECT_STALE_RETRIES => {
                    stale += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
                other => break other?,
            }
        };
        cam.size = img.dimensions();
        Ok(cam)
    }

    /// The snapshot URL.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The limits in force.
    pub fn config(&self) -> &HttpCameraConfig {
        &self.cfg
    }

    /// One snapshot: decoded, its age checked, with its capture time (camera clock, µs) and
    /// frame counter.
    fn fetch(&mut self) -> Result<(image::RgbImage, FrameInfo), CameraError> {
        let url = self.url.clone();
        let protocol = |message: String| CameraError::Http {
            url: url.clone(),
            kind: ErrorKind::Protocol,
            message,
        };
        let mut resp = self
            .agent
            .get(&self.url)
            .call()
            .map_err(|e| http_error(&url, &e))?;
        let status = resp.status().as_u16();
        if status != 200 {
            return Err(protocol(format!("HTTP status {status}")));
        }
        let header = |name: &str| -> Option<String> {
            resp.headers()
                .get(name)
                .and_then(|v| v.to_str().ok())
                .map(|v| v.trim().to_string())
        };
        let stamp = header(CAPTURE_TIME_HEADER)
            .ok_or_else(|| protocol(format!("no {CAPTURE_TIME_HEADER} header")))?;
        let stamp_us: u64 = stamp
            .parse()
            .map_err(|_| protocol(format!("{CAPTURE_TIME_HEADER} {stamp:?} is not a number")))?;
        let seq = match header(FRAME_SEQ_HEADER) {
            Some(s) => s
                .parse()
                .map_err(|_| protocol(format!("{FRAME_SEQ_HEADER} {s:?} is not a number")))?,
            None => self.seq + 1,
        };
        let body: Vec<u8> = resp
            .body_mut()
            .with_config()
            .limit(MAX_BODY)
            .read_to_vec()
            .map_err(|e| http_error(&url, &e))?;
        // The age is judged on arrival, before the decode: a stale frame is never used.
        let age_us = now_unix_us() - (stamp_us as i64 - self.cfg.clock_offset_us);
        let max_us = self.cfg.max_frame_age.as_micros() as i64;
        if age_us > max_us || age_us < -max_us {
            return Err(CameraError::Stale {
                url,
                age_ms: age_us as f64 * 1e-3,
                max_ms: max_us as f64 * 1e-3,
            });
        }
        let img = image::load_from_memory(&body)
            .map_err(|e| CameraError::Decode {
                path: url.clone().into(),
                message: e.to_string(),
            })?
            .to_rgb8();
        self.seq = seq;
        let (width, height) = img.dimensions();
        Ok((
            img,
            FrameInfo {
                width,
                height,
                stamp_us,
                seq,
            },
        ))
    }
}

impl Camera for HttpCamera {
    fn resolution(&mut self) -> Result<(u32, u32), CameraError> {
        Ok(self.size)
    }

    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, CameraError> {
        let expected = rgb_len(self.size.0, self.size.1);
        if rgb.len() != expected {
            return Err(CameraError::BufferSize {
                expected,
                got: rgb.len(),
            });
        }
        let (img, info) = self.fetch()?;
        if img.dimensions() != self.size {
            return Err(CameraError::SizeMismatch {
                path: self.url.clone().into(),
                expected: self.size,
                got: img.dimensions(),
            });
        }
        rgb.copy_from_slice(img.as_raw());
        Ok(info)
    }
}

impl CameraError {
    /// Whether this error is a frame refused for its age.
    pub fn is_stale(&self) -> bool {
        matches!(self, CameraError::Stale { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use core::sync::atomic::{AtomicI64, Ordering};
    use std::io::{BufRead, BufReader, Write};
    use std::net::TcpListener;
    use std::sync::Arc;

    fn png(w: u32, h: u32, v: u8) -> Vec<u8> {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([v, 2 * v, 3]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    /// A one-thread HTTP server answering every GET with a PNG stamped `now + skew` µs
    /// (`skew` settable while it runs); `None` for the header when `stamp` is false.
    fn serve(stamp: bool, skew: Arc<AtomicI64>) -> String {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        std::thread::spawn(move || {
            for (n, conn) in listener.incoming().enumerate() {
                let Ok(mut conn) = conn else { return };
                let mut reader = BufReader::new(conn.try_clone().unwrap());
                let mut line = String::new();
                while reader.read_line(&mut line).is_ok_and(|k| k > 2) {
                    line.clear();
                }
                let body = png(8, 6, 10);
                let mut head = format!(
                    "HTTP/1.1 200 OK\r\nContent-Type: image/png\r\nContent-Length: {}\r\n\
                     X-Frame-Seq: {}\r\nConnection: close\r\n",
                    body.len(),
                    n + 1
                );
                if stamp {
                    let t = now_unix_us() + skew.load(Ordering::SeqCst);
                    head.push_str(&format!("{CAPTURE_TIME_HEADER}: {t}\r\n"));
                }
                head.push_str("\r\n");
                let _ = conn.write_all(head.as_bytes());
                let _ = conn.write_all(&body);
            }
        });
        format!("http://{addr}/camera/base/snapshot.png")
    }

    #[test]
    fn a_fresh_snapshot_is_decoded_with_its_capture_time_and_counter() {
        let url = serve(true, Arc::new(AtomicI64::new(-5_000)));
        let mut cam = HttpCamera::connect(&url, HttpCameraConfig::default()).unwrap();
        assert_eq!(cam.resolution().unwrap(), (8, 6));
        let f = cam.capture().unwrap();
        assert_eq!((f.info.width, f.info.height, f.info.seq), (8, 6, 2));
        assert_eq!(&f.rgb[..3], &[10, 20, 3]);
        let age = now_unix_us() - f.info.stamp_us as i64;
        assert!((5_000..150_000).contains(&age), "age {age} µs");
    }

    #[test]
    fn a_frame_older_than_the_limit_is_refused_and_says_how_old() {
        let skew = Arc::new(AtomicI64::new(0));
        let url = serve(true, skew.clone());
        let mut cam = HttpCamera::connect(&url, HttpCameraConfig::default()).unwrap();
        skew.store(-400_000, Ordering::SeqCst);
        let e = cam.capture().unwrap_err();
        assert!(e.is_stale(), "{e}");
        assert_eq!(e.kind(), ErrorKind::FrameDropped);
        assert!(e.to_string().contains("ms old"), "{e}");
        // A camera clock far ahead is refused too: its ages cannot be trusted.
        skew.store(2_000_000, Ordering::SeqCst);
        assert!(cam.capture().unwrap_err().is_stale());
    }

    #[test]
    fn a_snapshot_without_a_capture_time_is_a_protocol_error() {
        let url = serve(false, Arc::new(AtomicI64::new(0)));
        let e = HttpCamera::connect(&url, HttpCameraConfig::default()).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Protocol);
        assert!(e.to_string().contains(CAPTURE_TIME_HEADER), "{e}");
    }

    #[test]
    fn a_server_that_is_gone_is_a_disconnect_within_the_deadline() {
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let t = std::time::Instant::now();
        let e = HttpCamera::connect(
            &format!("http://127.0.0.1:{port}/snapshot.jpg"),
            HttpCameraConfig::default(),
        )
        .unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
        assert!(t.elapsed() < Duration::from_secs(1));
    }

    #[test]
    fn a_server_that_never_answers_times_out() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/snapshot.jpg", listener.local_addr().unwrap());
        let t = std::time::Instant::now();
        let e = HttpCamera::connect(&url, HttpCameraConfig::default()).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
        assert!(
            t.elapsed() < Duration::from_millis(900),
            "{:?}",
            t.elapsed()
        );
        drop(listener);
    }

    #[test]
    fn only_http_urls_are_taken() {
        let e = HttpCamera::connect("ftp://x/y", HttpCameraConfig::default()).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::InvalidCommand);
    }
}
