use std::path::PathBuf;

use crate::weights::{NamingScheme, TensorProblem};

/// Everything a user, a file or the device can get wrong in this crate.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SegmentError {
    /// A tensor operation failed (shapes, device, dtype).
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An image file could not be decoded or encoded.
    #[error("{path}: cannot read or write the image: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
    /// A configuration, class list or metrics file could not be parsed.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// A weight file does not hold exactly the tensors the configuration needs.
    #[error("{path}: weights do not match the configuration ({scheme} names):{}", list_problems(.problems))]
    WeightsMismatch {
        /// The weight file.
        path: PathBuf,
        /// The naming scheme detected.
        scheme: NamingScheme,
        /// Every missing, unexpected and mis-shaped tensor, by name (never empty).
        problems: Vec<TensorProblem>,
    },
    /// A weight file uses none of the DINOv2 namings [`NamingScheme`] knows.
    #[error("{path}: no DINOv2 tensor names found (neither the original `cls_token` nor Hugging Face's `embeddings.cls_token`)")]
    UnknownNaming {
        /// The weight file.
        path: PathBuf,
    },
    /// An image or label has the wrong size.
    #[error("{path}: size {got_w}x{got_h}, expected {want_w}x{want_h}")]
    WrongSize {
        /// The file.
        path: PathBuf,
        /// Its width.
        got_w: u32,
        /// Its height.
        got_h: u32,
        /// Expected width.
        want_w: u32,
        /// Expected height.
        want_h: u32,
    },
    /// A label image is not 8- or 16-bit greyscale.
    #[error("{path}: label images must be 8- or 16-bit greyscale, this one is {colour}")]
    LabelFormat {
        /// The file.
        path: PathBuf,
        /// Its colour type.
        colour: String,
    },
    /// A label value is not in the class list.
    #[error("{path}: pixel ({x}, {y}) has label {value}, which the class list ({classes} classes) does not define")]
    UnknownLabel {
        /// The file.
        path: PathBuf,
        /// The label value.
        value: u16,
        /// Column.
        x: u32,
        /// Row.
        y: u32,
        /// Number of classes.
        classes: usize,
    },
    /// An image has no label, a label no image, or a mask no frame.
    #[error("{path}: no matching {missing}")]
    MissingPair {
        /// The file that has no partner.
        path: PathBuf,
        /// What is missing (a description with the expected path).
        missing: String,
    },
    /// A mask file names a class that is not in the class list.
    #[error("{path}: class `{name}` is not in the class list")]
    UnknownClass {
        /// The file.
        path: PathBuf,
        /// The class name found.
        name: String,
    },
    /// A dataset folder holds no frames.
    #[error("{path}: the dataset holds no frames")]
    EmptyDataset {
        /// The folder.
        path: PathBuf,
    },
    /// An input buffer does not match the size it is said to have.
    #[error("buffer has {got} values, expected {expected} for {width}x{height}x{channels}")]
    BufferSize {
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Channels.
        channels: usize,
    },
    /// Building the id map failed.
    #[error("id map: {0}")]
    Mask(#[from] docir_mask::MaskError),
}

impl SegmentError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn image(path: impl Into<PathBuf>, source: image::ImageError) -> Self {
        Self::Image {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parse(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Parse {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// One problem a line; a long list is cut after 24 (the rest counted), since a file of
/// another model size would otherwise print hundreds.
fn list_problems(problems: &[TensorProblem]) -> String {
    const SHOWN: usize = 24;
    let mut out: String = problems
        .iter()
        .take(SHOWN)
        .map(|p| format!("\n  {p}"))
        .collect();
    if problems.len() > SHOWN {
        out.push_str(&format!("\n  ... and {} more", problems.len() - SHOWN));
    }
    out
}

/// This crate's result type.
pub type Result<T> = core::result::Result<T, SegmentError>;
