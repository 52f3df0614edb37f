//! What can stop the deployment loop, and how driver errors map onto it.

use docir_policy::PolicyError;
use docir_robot::ErrorKind;
use docir_segment::SegmentError;

/// What can stop a step of the deployment loop.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeployError {
    /// A camera gave no frame (dropped, timed out, disconnected).
    #[error("{view} camera: {kind}: {message}")]
    Camera {
        /// `base` or `wrist`.
        view: &'static str,
        /// What went wrong.
        kind: ErrorKind,
        /// The driver's message.
        message: String,
    },
    /// A frame of another size than the policy was trained on.
    #[error("{view} camera gives {got:?} frames, the policy expects {expected:?}")]
    FrameSize {
        /// `base` or `wrist`.
        view: &'static str,
        /// Width and height received.
        got: (usize, usize),
        /// Width and height expected.
        expected: (usize, usize),
    },
    /// The arm driver (or the safety envelope in front of it) refused or failed.
    #[error("arm: {message}")]
    Arm {
        /// The error kind.
        kind: ErrorKind,
        /// The driver's message.
        message: String,
    },
    /// The gripper driver failed.
    #[error("gripper: {kind}: {message}")]
    Gripper {
        /// The error kind.
        kind: ErrorKind,
        /// The driver's message (a Robotiq fault code, the OS's words).
        message: String,
    },
    /// The target is in neither view's segmentation.
    #[error("the segmentation shows no `{target}` in either view")]
    TargetNotSeen {
        /// The target's class name.
        target: String,
    },
    /// The target name is not a class the perception knows.
    #[error("`{target}` is not an object class of the segmenter (known: {known})")]
    UnknownTarget {
        /// The target's name.
        target: String,
        /// The known object classes.
        known: String,
    },
    /// The user interrupted (Ctrl-C, SIGTERM).
    #[error("interrupted")]
    Interrupted,
    /// The policy's action is not finite: the whole action (arm and gripper) is refused.
    #[error("refused a non-finite action {0:?} (arm and gripper): the policy is broken")]
    InvalidAction([f32; 4]),
    /// The per-view segmenters do not share one class list (the target is named once, and
    /// both views' ids are read through one id map).
    #[error("the {view} segmenter's classes differ from the base segmenter's: {detail}")]
    ClassMismatch {
        /// Which segmenter differs.
        view: &'static str,
        /// The first difference.
        detail: String,
    },
    /// The per-step run log could not be written.
    #[error("run log {path}: {message}")]
    Log {
        /// The log file.
        path: String,
        /// What failed.
        message: String,
    },
    /// The segmenter failed.
    #[error(transparent)]
    Segment(#[from] SegmentError),
    /// The policy failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The scene (simulator or operator) failed.
    #[error("scene: {0}")]
    Scene(String),
}

impl DeployError {
    /// Whether a camera delivered no usable frame this time (dropped, or older than its limit
    /// on arrival) while its link stands: the next period may bring one.
    pub fn is_dropped_frame(&self) -> bool {
        matches!(
            self,
            DeployError::Camera {
                kind: ErrorKind::FrameDropped,
                ..
            }
        )
    }

    /// Whether a device's link is gone (disconnected, or no answer within its deadline): the
    /// session cannot go on to another episode.
    pub fn is_link_lost(&self) -> bool {
        match self {
            DeployError::Camera { kind, .. }
            | DeployError::Arm { kind, .. }
            | DeployError::Gripper { kind, .. } => {
                matches!(kind, ErrorKind::Disconnected | ErrorKind::Timeout)
            }
            _ => false,
        }
    }
}

/// An arm driver's (or the envelope's) error, with its message.
pub(super) fn arm_error<E: docir_robot::Error>(e: E) -> DeployError {
    DeployError::Arm {
        kind: e.kind(),
        message: format!("{e}"),
    }
}

/// A gripper driver's error.
pub(super) fn gripper_error<E: docir_robot::Error>(e: E) -> DeployError {
    DeployError::Gripper {
        kind: e.kind(),
        message: e.to_string(),
    }
}

/// A camera's error, naming the view.
pub(super) fn camera_error<E: docir_robot::Error>(view: &'static str) -> impl Fn(E) -> DeployError {
    move |e| DeployError::Camera {
        view,
        kind: e.kind(),
        message: e.to_string(),
    }
}
