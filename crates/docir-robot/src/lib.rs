#![cfg_attr(not(feature = "std"), no_std)]
#![doc = include_str!("../README.md")]
#![warn(missing_docs)]
#![warn(missing_debug_implementations)]

mod envelope;
mod error;
mod traits;
mod types;

pub mod modbus;

#[cfg(feature = "std")]
pub mod camera;
#[cfg(feature = "std")]
pub mod mock;
#[cfg(feature = "std")]
pub mod robotiq_peer;

#[cfg(feature = "franka")]
pub mod franka;
#[cfg(feature = "http")]
pub mod http_camera;
#[cfg(feature = "robotiq")]
pub mod robotiq;
#[cfg(feature = "sim")]
pub mod sim;

pub use envelope::{
    Decision, EnvelopeConfig, EnvelopeStats, LimitStrategy, Recover, SafeArm, SafeArmError,
    SafetyEnvelope, SafetyError, Violation, Workspace, WARN_INTERVAL_US,
};
pub use error::{Error, ErrorKind, ErrorType};
#[cfg(feature = "std")]
pub use traits::StdClock;
pub use traits::{Arm, Camera, Clock, Gripper, ManualClock};
#[cfg(feature = "std")]
pub use types::Frame;
pub use types::{
    rgb_len, ArmState, EeDeltaCommand, FrameInfo, GripperCommand, GripperState, Vec3, ARM_DOF,
};
