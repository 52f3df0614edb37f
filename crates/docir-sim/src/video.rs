//! Episodes as animated GIFs (feature `video`): frames laid out side by side into one strip
//! per step, and the strips written through the `gif` crate's encoder with a 256-colour
//! palette per frame. Used by `evaluate --gif`, `sim_to_real --gif` and the Python package.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// An RGB image borrowed from the caller: `height * width * 3` bytes, row-major HWC.
#[derive(Debug, Clone, Copy)]
pub struct RgbFrame<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// The pixels.
    pub rgb: &'a [u8],
}

/// What can go wrong writing a GIF.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VideoError {
    /// No frames were given.
    #[error("a GIF needs at least one frame")]
    NoFrames,
    /// A frame whose buffer does not match its size, or whose size differs from the first's.
    #[error("frame {index}: {reason}")]
    BadFrame {
        /// Index of the frame.
        index: usize,
        /// What is wrong with it.
        reason: String,
    },
    /// A non-positive or non-finite frame rate.
    #[error("frame rate {0} must be positive and finite")]
    BadFps(f64),
    /// The file could not be created or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The encoder refused the data.
    #[error("GIF encoder: {0}")]
    Encode(String),
}

/// GIF sizes are 16-bit.
const MAX_SIDE: usize = u16::MAX as usize;

/// Writes `frames` as a looping animated GIF at `fps` frames per second (GIF delays are in
/// hundredths of a second, so the rate is rounded to one of 100 / k).
///
/// # Errors
/// [`VideoError::NoFrames`], [`VideoError::BadFrame`] for a buffer that does not match its
/// size or a size unlike the first frame's, [`VideoError::BadFps`], [`VideoError::Io`].
pub fn write_gif(path: &Path, frames: &[RgbFrame<'_>], fps: f64) -> Result<(), VideoError> {
    let first = frames.first().ok_or(VideoError::NoFrames)?;
    if !(fps.is_finite() && fps > 0.0) {
        return Err(VideoError::BadFps(fps));
    }
    for (index, f) in frames.iter().enumerate() {
        let bad = |reason: String| VideoError::BadFrame { index, reason };
        if f.width == 0 || f.height == 0 || f.width > MAX_SIDE || f.height > MAX_SIDE {
            return Err(bad(format!(
                "size {}x{} must be 1..=65535",
                f.width, f.height
            )));
        }
        if f.rgb.len() != f.width * f.height * 3 {
            return Err(bad(format!(
                "{} bytes for {}x{} RGB (expected {})",
                f.rgb.len(),
                f.width,
                f.height,
                f.width * f.height * 3
            )));
        }
        if (f.width, f.height) != (first.width, first.height) {
            return Err(bad(format!(
                "size {}x{} differs from the first frame's {}x{}",
                f.width, f.height, first.width, first.height
            )));
        }
    }
    let io = |source: std::io::Error| VideoError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = BufWriter::new(File::create(path).map_err(io)?);
    // Sizes were checked against MAX_SIDE above.
    let (w, h) = (first.width as u16, first.height as u16);
    let mut enc =
        gif::Encoder::new(file, w, h, &[]).map_err(|e| VideoError::Encode(e.to_string()))?;
    enc.set_repeat(gif::Repeat::Infinite)
        .map_err(|e| VideoError::Encode(e.to_string()))?;
    let delay = (100.0 / fps).round().clamp(1.0, f64::from(u16::MAX)) as u16;
    for f in frames {
        // Speed 10: the encoder's suggested trade-off between palette quality and time.
        let mut frame = gif::Frame::from_rgb_speed(w, h, f.rgb, 10);
        frame.delay = delay;
        enc.write_frame(&frame)
            .map_err(|e| VideoError::Encode(e.to_string()))?;
    }
    let file = enc
        .into_inner()
        .map_err(|e| VideoError::Encode(e.to_string()))?;
    file.into_inner().map_err(|e| io(e.into_error()))?;
    Ok(())
}

/// Lays images out left to right on a black strip as tall as the tallest, `gap` pixels apart.
pub fn hstack(images: &[RgbFrame<'_>], gap: usize) -> (usize, usize, Vec<u8>) {
    let height = images.iter().map(|i| i.height).max().unwrap_or(0);
    let width =
        images.iter().map(|i| i.width).sum::<usize>() + gap * images.len().saturating_sub(1);
    let mut out = vec![0u8; width * height * 3];
    let mut x0 = 0;
    for img in images {
        if img.rgb.len() == img.width * img.height * 3 {
            for y in 0..img.height {
                let src = &img.rgb[y * img.width * 3..(y + 1) * img.width * 3];
                let dst = (y * width + x0) * 3;
                out[dst..dst + img.width * 3].copy_from_slice(src);
            }
        }
        x0 += img.width + gap;
    }
    (width, height, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gif_round_trips_its_size_frame_count_and_colours() {
        let dir = std::env::temp_dir().join(format!("docir-video-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.gif");
        let red = [255u8, 0, 0].repeat(6);
        let blue = [0u8, 0, 255].repeat(6);
        let frames = [
            RgbFrame {
                width: 3,
                height: 2,
                rgb: &red,
            },
            RgbFrame {
                width: 3,
                height: 2,
                rgb: &blue,
            },
        ];
        write_gif(&path, &frames, 20.0).unwrap();
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut dec = opts.read_info(File::open(&path).unwrap()).unwrap();
        assert_eq!((dec.width(), dec.height()), (3, 2));
        let mut seen = Vec::new();
        while let Some(f) = dec.read_next_frame().unwrap() {
            assert_eq!(f.delay, 5);
            seen.push([f.buffer[0], f.buffer[1], f.buffer[2]]);
        }
        assert_eq!(seen, vec![[255, 0, 0], [0, 0, 255]]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_frames_are_refused_and_named() {
        let px = [0u8; 12];
        let a = RgbFrame {
            width: 2,
            height: 2,
            rgb: &px,
        };
        let b = RgbFrame {
            width: 4,
            height: 1,
            rgb: &px,
        };
        let p = std::env::temp_dir().join("docir-never-written.gif");
        assert!(matches!(
            write_gif(&p, &[], 10.0),
            Err(VideoError::NoFrames)
        ));
        assert!(matches!(
            write_gif(&p, &[a, b], 10.0),
            Err(VideoError::BadFrame { index: 1, .. })
        ));
        let short = RgbFrame {
            width: 3,
            height: 2,
            rgb: &px,
        };
        assert!(matches!(
            write_gif(&p, &[short], 10.0),
            Err(VideoError::BadFrame { index: 0, .. })
        ));
        assert!(matches!(
            write_gif(&p, &[a], 0.0),
            Err(VideoError::BadFps(_))
        ));
    }

    #[test]
    fn hstack_places_images_left_to_right_with_the_gap() {
        let a = [1u8; 3 * 2 * 2];
        let b = [2u8; 3];
        let (w, h, out) = hstack(
            &[
                RgbFrame {
                    width: 2,
                    height: 2,
                    rgb: &a,
                },
                RgbFrame {
                    width: 1,
                    height: 1,
                    rgb: &b,
                },
            ],
            1,
        );
        assert_eq!((w, h), (4, 2));
        let px = |x: usize, y: usize| out[(y * w + x) * 3];
        assert_eq!(
            [px(0, 0), px(1, 1), px(2, 0), px(3, 0), px(3, 1)],
            [1, 1, 0, 2, 0]
        );
    }
}
