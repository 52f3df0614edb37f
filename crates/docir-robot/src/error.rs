//! Error kinds shared by every trait, in the embedded-hal style.
//!
//! # For implementers
//! Each backend keeps its own structured error type (with the frame, register or value that
//! went wrong) and maps it onto an [`ErrorKind`] through [`Error::kind`], so generic code can
//! react to the *class* of failure (retry on [`ErrorKind::Timeout`], stop on
//! [`ErrorKind::DeviceFault`]) without knowing the backend.

use core::fmt;

/// A device-independent class of failure.
///
/// Generic deployment code matches on this; backends keep the details in their own error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The device did not answer within its deadline.
    Timeout,
    /// The link to the device is gone (socket closed, cable unplugged, EOF).
    Disconnected,
    /// The device answered something malformed (bad CRC, wrong id, exception response).
    Protocol,
    /// The device reports a fault (gripper fault code, robot reflex, emergency stop).
    DeviceFault,
    /// The device is not ready for this call (gripper not activated, arm not started).
    NotReady,
    /// A command was refused by the safety envelope.
    SafetyViolation,
    /// A command or argument was invalid (NaN, ∞, out of range, wrong buffer size).
    InvalidCommand,
    /// A camera had no new frame this period.
    FrameDropped,
    /// Anything else.
    Other,
}

impl ErrorKind {
    /// A short lower-case description.
    pub const fn as_str(self) -> &'static str {
        match self {
            ErrorKind::Timeout => "device timed out",
            ErrorKind::Disconnected => "device disconnected",
            ErrorKind::Protocol => "malformed response from device",
            ErrorKind::DeviceFault => "device reports a fault",
            ErrorKind::NotReady => "device not ready",
            ErrorKind::SafetyViolation => "command refused by the safety envelope",
            ErrorKind::InvalidCommand => "invalid command",
            ErrorKind::FrameDropped => "camera dropped a frame",
            ErrorKind::Other => "other robot error",
        }
    }
}

impl fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl core::error::Error for ErrorKind {}

/// An error that can be classified into an [`ErrorKind`] and shown to a person (`Display`).
pub trait Error: fmt::Debug + fmt::Display {
    /// The class of this error.
    fn kind(&self) -> ErrorKind;
}

impl Error for ErrorKind {
    fn kind(&self) -> ErrorKind {
        *self
    }
}

impl Error for core::convert::Infallible {
    fn kind(&self) -> ErrorKind {
        match *self {}
    }
}

/// Supertrait that names a device's error type once for all its capability traits.
pub trait ErrorType {
    /// The error every method of this device returns.
    type Error: Error;
}

impl<T: ErrorType + ?Sized> ErrorType for &mut T {
    type Error = T::Error;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_display_and_self_classify() {
        let all = [
            ErrorKind::Timeout,
            ErrorKind::Disconnected,
            ErrorKind::Protocol,
            ErrorKind::DeviceFault,
            ErrorKind::NotReady,
            ErrorKind::SafetyViolation,
            ErrorKind::InvalidCommand,
            ErrorKind::FrameDropped,
            ErrorKind::Other,
        ];
        for (i, k) in all.iter().enumerate() {
            assert_eq!(k.kind(), *k);
            assert!(!k.as_str().is_empty());
            for other in &all[i + 1..] {
                assert_ne!(k.as_str(), other.as_str());
            }
        }
    }
}
