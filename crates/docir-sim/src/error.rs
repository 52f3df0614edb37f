//! The simulator's error type.

use std::path::PathBuf;

/// Everything a user, a config file or a state file can get wrong.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// The configuration is inconsistent or impossible (names the field and the problem).
    #[error("invalid config: {field}: {reason}")]
    Config {
        /// The offending field, as written in TOML (`objects.region`, `cameras.base.eye`, ...).
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The TOML text could not be parsed into an [`crate::config::EnvConfig`].
    #[error("cannot parse config {source_name}: {message}")]
    ConfigParse {
        /// File name or `<string>`.
        source_name: String,
        /// The parser's message (line and column included).
        message: String,
    },
    /// A colour name that no palette defines.
    #[error("unknown palette entry {name:?} in {field} (known: {known})")]
    UnknownColour {
        /// The unknown name.
        name: String,
        /// Where it was used.
        field: String,
        /// The names the palette defines, comma separated.
        known: String,
    },
    /// Random placement did not find a non-overlapping layout.
    #[error("cannot place {objects} objects in the region after {attempts} attempts (seed {seed}): region too small or separation too large")]
    Placement {
        /// Objects that had to be placed.
        objects: usize,
        /// Attempts made.
        attempts: usize,
        /// The episode seed.
        seed: u64,
    },
    /// An action with a NaN or infinite component.
    #[error(
        "non-finite action component {index} = {value} (actions must be finite; see `Action`)"
    )]
    NonFiniteAction {
        /// Index in `[dx, dy, dz, gripper]`.
        index: usize,
        /// The value.
        value: f32,
    },
    /// `step` was called before `reset`, or after the episode ended without a reset.
    #[error("step called on an episode that has ended or was never reset; call reset first")]
    NeedsReset,
    /// A batch of actions whose length does not match the number of environments.
    #[error("got {got} actions for {expected} environments")]
    BatchSize {
        /// Actions given.
        got: usize,
        /// Environments in the vector env.
        expected: usize,
    },
    /// A state file could not be read or written.
    #[error("state file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A state file exists but its contents are not a valid state bank.
    #[error("corrupt state file {path}: {reason}")]
    CorruptState {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A stored state does not fit the configured scene.
    #[error("state bank entry {index} does not match the config: {reason}")]
    StateMismatch {
        /// Index in the bank.
        index: usize,
        /// What differs.
        reason: String,
    },
    /// The state bank is empty.
    #[error("state bank is empty; generate Pick success states first")]
    EmptyBank,
    /// The id map could not be built (too many objects for `docir-mask`).
    #[error("segmentation id map: {0}")]
    IdMap(#[from] docir_mask::MaskError),
    /// Loading the robot description or meshes failed.
    #[error("robot assets: {0}")]
    Assets(String),
    /// The inverse kinematics of a control step failed (a non-finite target or joint state).
    #[error("inverse kinematics: {0}")]
    Kinematics(#[from] crate::kinematics::KinematicsError),
    /// An environment snapshot could not be taken or restored (another environment's or
    /// config's, or an environment that keeps none).
    #[error("environment snapshot: {0}")]
    Snapshot(String),
}

impl SimError {
    /// Shorthand for [`SimError::Config`].
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        SimError::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
