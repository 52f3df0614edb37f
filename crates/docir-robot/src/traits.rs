//! The capability traits: [`Arm`], [`Gripper`], [`Camera`], and the [`Clock`] the safety
//! envelope reads.
//!
//! # For users
//! Write the deployment loop against these traits once; it then drives
//! [`SimRobot`](crate::sim) on a laptop and the Franka / Robotiq / camera backends on hardware.
//! Wrap the arm in a [`SafeArm`](crate::SafeArm) before handing it policy outputs.
//!
//! # For implementers
//! Every method is fallible and takes `&mut self` (a hardware call can always fail, and
//! exclusive access keeps request/response pairs from interleaving). Take the bus or socket by
//! value in `new()`. Map your error onto an [`ErrorKind`](crate::ErrorKind) with
//! [`Error::kind`](crate::Error::kind).

use crate::error::ErrorType;
use crate::types::{ArmState, EeDeltaCommand, FrameInfo, GripperCommand, GripperState};

/// A position-controlled arm commanded by end-effector displacements at the control rate.
pub trait Arm: ErrorType {
    /// Reads the latest measured state.
    fn state(&mut self) -> Result<ArmState, Self::Error>;

    /// Moves the TCP by `cmd.delta` over the next control period (orientation held).
    ///
    /// The driver does not check limits: only [`SafeArm`](crate::SafeArm) should call this.
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), Self::Error>;

    /// Stops and holds the current pose (zero velocity). Must be safe to call at any time,
    /// repeatedly.
    fn hold(&mut self) -> Result<(), Self::Error>;

    /// Starts a motion session: the arm accepts motion commands from now on (Franka: the
    /// 1 kHz torque-level loop starts, holding the current pose). Call it only once the
    /// checks and the operator's confirmation are done. By default a no-op, for arms that
    /// are always ready (simulated, mocks).
    fn start_motion(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }

    /// Ends the motion session cleanly: the arm comes to rest where it is and the controller
    /// leaves motion control the proper way. Safe to call when no session runs. By default a
    /// no-op.
    fn stop_motion(&mut self) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// A parallel gripper.
pub trait Gripper: ErrorType {
    /// Makes the gripper ready for motion commands (Robotiq: the activation sequence).
    /// A no-op for grippers that need none.
    fn activate(&mut self) -> Result<(), Self::Error>;

    /// Starts a motion towards `cmd.position`; returns without waiting for it to finish.
    fn command(&mut self, cmd: &GripperCommand) -> Result<(), Self::Error>;

    /// Reads the latest state, including the grasp flag.
    fn state(&mut self) -> Result<GripperState, Self::Error>;

    /// Opens fully ([`GripperCommand::open`]).
    fn open(&mut self) -> Result<(), Self::Error> {
        self.command(&GripperCommand::open())
    }

    /// Closes fully ([`GripperCommand::close`]); the fingers stop on an object.
    fn close(&mut self) -> Result<(), Self::Error> {
        self.command(&GripperCommand::close())
    }
}

/// An RGB camera (`u8`, HWC row-major, 3 channels).
pub trait Camera: ErrorType {
    /// The frame size `(width, height)` this camera delivers.
    fn resolution(&mut self) -> Result<(u32, u32), Self::Error>;

    /// Writes the next frame into `rgb` (exactly `width * height * 3` bytes, else an error of
    /// kind [`InvalidCommand`](crate::ErrorKind::InvalidCommand)) and returns its metadata.
    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, Self::Error>;

    /// Captures the next frame into a new buffer.
    #[cfg(feature = "std")]
    fn capture(&mut self) -> Result<crate::types::Frame, Self::Error> {
        let (w, h) = self.resolution()?;
        let mut rgb = std::vec![0u8; crate::types::rgb_len(w, h)];
        let info = self.capture_into(&mut rgb)?;
        Ok(crate::types::Frame { info, rgb })
    }
}

/// A monotonic clock in microseconds, the time base of the safety envelope's watchdog.
pub trait Clock {
    /// Microseconds since an arbitrary fixed origin; never decreases.
    fn now_us(&mut self) -> u64;
}

impl<T: Clock + ?Sized> Clock for &mut T {
    fn now_us(&mut self) -> u64 {
        T::now_us(self)
    }
}

/// The wall clock (`std::time::Instant`), origin at construction.
#[cfg(feature = "std")]
#[derive(Debug, Clone, Copy)]
pub struct StdClock {
    origin: std::time::Instant,
}

#[cfg(feature = "std")]
impl StdClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        Self {
            origin: std::time::Instant::now(),
        }
    }
}

#[cfg(feature = "std")]
impl Default for StdClock {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(feature = "std")]
impl Clock for StdClock {
    fn now_us(&mut self) -> u64 {
        u64::try_from(self.origin.elapsed().as_micros()).unwrap_or(u64::MAX)
    }
}

/// A clock that only moves when told to: for tests and for simulated time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ManualClock {
    /// The current time, µs.
    pub now_us: u64,
}

impl ManualClock {
    /// Moves the clock forward by `dt_us`.
    pub fn advance(&mut self, dt_us: u64) {
        self.now_us = self.now_us.saturating_add(dt_us);
    }
}

impl Clock for ManualClock {
    fn now_us(&mut self) -> u64 {
        self.now_us
    }
}

impl<T: Arm + ?Sized> Arm for &mut T {
    fn state(&mut self) -> Result<ArmState, Self::Error> {
        T::state(self)
    }
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), Self::Error> {
        T::command_ee_delta(self, cmd)
    }
    fn hold(&mut self) -> Result<(), Self::Error> {
        T::hold(self)
    }
    fn start_motion(&mut self) -> Result<(), Self::Error> {
        T::start_motion(self)
    }
    fn stop_motion(&mut self) -> Result<(), Self::Error> {
        T::stop_motion(self)
    }
}

impl<T: Gripper + ?Sized> Gripper for &mut T {
    fn activate(&mut self) -> Result<(), Self::Error> {
        T::activate(self)
    }
    fn command(&mut self, cmd: &GripperCommand) -> Result<(), Self::Error> {
        T::command(self, cmd)
    }
    fn state(&mut self) -> Result<GripperState, Self::Error> {
        T::state(self)
    }
    fn open(&mut self) -> Result<(), Self::Error> {
        T::open(self)
    }
    fn close(&mut self) -> Result<(), Self::Error> {
        T::close(self)
    }
}

impl<T: Camera + ?Sized> Camera for &mut T {
    fn resolution(&mut self) -> Result<(u32, u32), Self::Error> {
        T::resolution(self)
    }
    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, Self::Error> {
        T::capture_into(self, rgb)
    }
}
