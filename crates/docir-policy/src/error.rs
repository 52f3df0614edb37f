//! The crate's error type.

use alloc::string::String;
use alloc::vec::Vec;
use std::path::PathBuf;

/// Everything that can go wrong while building, training, saving or loading a policy.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// A tensor operation failed inside candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The disentangler rejected an observation or an id map.
    #[error("masking observation of env {env}: {source}")]
    Mask {
        /// Index of the env in the batch.
        env: usize,
        /// What docir-mask reported.
        source: docir_mask::MaskError,
    },
    /// The simulator failed.
    #[error("simulator: {0}")]
    Sim(#[from] docir_sim::error::SimError),
    /// An observation does not match the observation spec the network was built for.
    #[error("observation of env {env} does not match the spec: {what}")]
    ObsMismatch {
        /// Index of the env in the batch.
        env: usize,
        /// What differs (expected vs found).
        what: String,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A checkpoint's tensors do not match the network its config describes.
    #[error("checkpoint {path} does not match the network:\n{report}")]
    CheckpointMismatch {
        /// The weights file.
        path: PathBuf,
        /// One line per missing, unexpected or mis-shaped tensor.
        report: String,
    },
    /// A weight tensor of a checkpoint holds NaN or infinite values.
    #[error("checkpoint {path}: weight `{tensor}` has {count} non-finite values (of {total})")]
    NonFiniteWeight {
        /// The weights file.
        path: PathBuf,
        /// The tensor's name (its checkpoint key, e.g. `trunk.0.weight`).
        tensor: String,
        /// How many of its values are NaN or ±∞.
        count: usize,
        /// How many values it has.
        total: usize,
    },
    /// The network produced a NaN or infinite output (before any clamping): a fault, not an
    /// action.
    #[error("policy output {component} of sample {sample} is not finite ({value})")]
    NonFiniteOutput {
        /// Row of the batch.
        sample: usize,
        /// Which output.
        component: OutputComponent,
        /// The offending value (NaN, +∞ or −∞).
        value: f32,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A JSON or TOML file could not be parsed or written.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// Drawing the learning curve failed.
    #[error("plot {path}: {message}")]
    Plot {
        /// The image file.
        path: PathBuf,
        /// What plotters reported.
        message: String,
    },
    /// `--resume` found a run's progress but no checkpoint it can continue from: it refuses
    /// rather than start over from step 0 in a directory that holds a run.
    #[error(
        "cannot resume {dir}: it holds progress ({}) but no readable checkpoint to continue \
         from: {reason}. Refusing to start over from step 0: make a complete checkpoint the \
         run's latest (rename its directory to latest/), or move the run aside and start \
         afresh",
        .found.join("; ")
    )]
    NoCheckpointToResume {
        /// The run directory.
        dir: PathBuf,
        /// What was found: `metrics.csv` rows, pointers, checkpoint directories (with the
        /// step each records, or why it has none).
        found: Vec<String>,
        /// Why none of it can be resumed from.
        reason: String,
    },
    /// A line of `metrics.csv` other than the last is malformed: not a torn write, so it is
    /// not repaired.
    #[error("{path}: line {line} is corrupt ({what}); only a torn last line is repaired")]
    CorruptMetrics {
        /// The metrics file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        what: String,
    },
    /// The requested device is not available in this build.
    #[error("device {0:?} is not available: {1}")]
    Device(String, String),
}

/// One component of the policy's output, as [`PolicyError::NonFiniteOutput`] names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum OutputComponent {
    /// The arm mean along `axis` (0 = x, 1 = y, 2 = z), deterministic action.
    ArmMean {
        /// 0, 1 or 2.
        axis: usize,
    },
    /// The sampled (unclipped) arm action along `axis`, stochastic action.
    ArmSample {
        /// 0, 1 or 2.
        axis: usize,
    },
    /// The gripper logit (for a sampled action: its close probability).
    GripperLogit,
}

impl core::fmt::Display for OutputComponent {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let axis = |a: usize| ["x", "y", "z"].get(a).copied().unwrap_or("?");
        match *self {
            OutputComponent::ArmMean { axis: a } => write!(f, "arm mean {}", axis(a)),
            OutputComponent::ArmSample { axis: a } => write!(f, "arm sample {}", axis(a)),
            OutputComponent::GripperLogit => f.write_str("gripper logit"),
        }
    }
}

impl PolicyError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        PolicyError::Io {
            path: path.into(),
            source,
        }
    }

    /// Wraps a parse or serialisation error with the path it concerns.
    pub fn format(path: impl Into<PathBuf>, message: impl core::fmt::Display) -> Self {
        PolicyError::Format {
            path: path.into(),
            message: alloc::format!("{message}"),
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = PolicyError> = core::result::Result<T, E>;
