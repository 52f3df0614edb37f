//! Robotiq 2F-85 / 2F-140 gripper over Modbus RTU (feature `robotiq`).
//!
//! The gripper is Modbus slave 9 at 115200 baud, 8N1. Commands are three registers written
//! from 0x03E8 (function 16), status is three input registers read from 0x07D0 (function 4);
//! see [`crate::modbus`] for the layout. Two transports carry the same RTU frames:
//!
//! * a serial port (USB–RS485 adapter): [`Robotiq2F::open_serial`], through `serialport`
//!   without its libudev feature;
//! * TCP carrying raw RTU frames (serial-to-Ethernet gateways, a robot tool port tunnelled
//!   to a socket): [`Robotiq2F::connect_tcp`].
//!
//! Every exchange is bounded by [`RobotiqConfig::timeout`]; a closed link is
//! [`RobotiqError::Disconnected`], a malformed answer [`RobotiqError::Frame`], a gripper fault
//! [`RobotiqError::Fault`]. Nothing here panics on what the device sends.

use core::time::Duration;
use std::io::{self, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::string::{String, ToString};
use std::time::Instant;

use crate::error::{Error, ErrorKind, ErrorType};
use crate::modbus::{
    self, FrameError, RobotiqFault, RobotiqRequest, RobotiqStatus, MAX_RESPONSE_LEN,
    ROBOTIQ_SLAVE_ID,
};
use crate::traits::Gripper;
use crate::types::{GripperCommand, GripperState};

/// Errors of the Robotiq driver.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobotiqError {
    /// The port could not be opened or connected.
    #[error("robotiq: cannot open {port}: {message}")]
    Open {
        /// Serial device or TCP address.
        port: String,
        /// Why.
        message: String,
    },
    /// No complete answer within the timeout.
    #[error("robotiq: {op} timed out after {timeout_ms} ms ({received} bytes received)")]
    Timeout {
        /// The exchange (`"write"`, `"status"`).
        op: &'static str,
        /// Bytes of the answer received before the deadline.
        received: usize,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// The link closed (EOF, reset, broken pipe).
    #[error("robotiq: connection lost during {op}: {message}")]
    Disconnected {
        /// The exchange.
        op: &'static str,
        /// The OS's words.
        message: String,
    },
    /// Another I/O failure.
    #[error("robotiq: I/O error during {op}: {source}")]
    Io {
        /// The exchange.
        op: &'static str,
        /// The OS error.
        source: io::Error,
    },
    /// The answer was malformed (bad CRC, wrong slave, exception, wrong length).
    #[error("robotiq: bad response to {op}: {source}")]
    Frame {
        /// The exchange.
        op: &'static str,
        /// What was wrong.
        source: FrameError,
    },
    /// The gripper reports a fault (`gFLT`).
    #[error("robotiq: gripper fault {code:#04x}: {fault}")]
    Fault {
        /// The decoded fault.
        fault: RobotiqFault,
        /// The raw `gFLT` code.
        code: u8,
    },
    /// A motion was commanded before activation completed.
    #[error("robotiq: gripper not activated (call activate() first)")]
    NotActivated,
    /// Activation did not complete in time.
    #[error("robotiq: activation did not complete within {0:?}")]
    ActivationTimeout(Duration),
    /// A command value is not a finite fraction in [0, 1].
    #[error("robotiq: invalid command: {0}")]
    InvalidCommand(String),
}

impl Error for RobotiqError {
    fn kind(&self) -> ErrorKind {
        match self {
            RobotiqError::Open { .. } | RobotiqError::Disconnected { .. } => {
                ErrorKind::Disconnected
            }
            RobotiqError::Timeout { .. } | RobotiqError::ActivationTimeout(_) => ErrorKind::Timeout,
            RobotiqError::Io { .. } => ErrorKind::Other,
            RobotiqError::Frame { .. } => ErrorKind::Protocol,
            RobotiqError::Fault { .. } => ErrorKind::DeviceFault,
            RobotiqError::NotActivated => ErrorKind::NotReady,
            RobotiqError::InvalidCommand(_) => ErrorKind::InvalidCommand,
        }
    }
}

/// A byte stream that carries RTU frames, with a settable read timeout.
///
/// # For implementers
/// `read` must return `Ok(0)` only at end of stream and an error of kind `TimedOut` or
/// `WouldBlock` when the timeout passes.
pub trait RtuPort: Read + Write {
    /// Sets how long one `read` may block (never zero).
    fn set_read_timeout(&mut self, timeout: Duration) -> io::Result<()>;
    /// Drops any bytes already received (a late answer to a timed-out request).
    fn discard_input(&mut self) -> io::Result<()>;
}

impl RtuPort for TcpStream {
    fn set_read_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        TcpStream::set_read_timeout(self, Some(timeout.max(Duration::from_millis(1))))
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.set_nonblocking(true)?;
        let mut buf = [0u8; 256];
        let result = loop {
            match self.read(&mut buf) {
                // EOF: leave it for the exchange to report.
                Ok(0) => break Ok(()),
                Ok(_) => continue,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => break Err(e),
            }
        };
        self.set_nonblocking(false)?;
        result
    }
}

/// A serial port (`serialport`, no libudev) as an [`RtuPort`].
pub struct SerialRtu(pub std::boxed::Box<dyn serialport::SerialPort>);

impl core::fmt::Debug for SerialRtu {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_tuple("SerialRtu").field(&self.0.name()).finish()
    }
}

impl Read for SerialRtu {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.0.read(buf)
    }
}

impl Write for SerialRtu {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.0.flush()
    }
}

impl RtuPort for SerialRtu {
    fn set_read_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        self.0
            .set_timeout(timeout.max(Duration::from_millis(1)))
            .map_err(io::Error::from)
    }
    fn discard_input(&mut self) -> io::Result<()> {
        self.0
            .clear(serialport::ClearBuffer::Input)
            .map_err(io::Error::from)
    }
}

/// Driver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotiqConfig {
    /// Modbus slave id (9 unless reconfigured).
    pub slave: u8,
    /// Deadline of one request/response exchange.
    pub timeout: Duration,
    /// Deadline of the whole activation sequence (the fingers sweep fully: a few seconds).
    pub activation_timeout: Duration,
    /// Pause between status polls while waiting.
    pub poll_interval: Duration,
    /// Finger stroke, m: 0.140 for the 2F-140, 0.085 for the 2F-85.
    pub stroke_m: f32,
}

impl Default for RobotiqConfig {
    /// Slave 9, 100 ms per exchange, 10 s activation, 20 ms polls, 2F-140 stroke.
    fn default() -> Self {
        Self {
            slave: ROBOTIQ_SLAVE_ID,
            timeout: Duration::from_millis(100),
            activation_timeout: Duration::from_secs(10),
            poll_interval: Duration::from_millis(20),
            stroke_m: 0.140,
        }
    }
}

fn classify_io(op: &'static str, e: io::Error) -> RobotiqError {
    match e.kind() {
        io::ErrorKind::BrokenPipe
        | io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::NotConnected
        | io::ErrorKind::UnexpectedEof => RobotiqError::Disconnected {
            op,
            message: e.to_string(),
        },
        _ => RobotiqError::Io { op, source: e },
    }
}

/// Sends `request` and reads one complete response into `buf`, bounded by `timeout`.
/// Returns the response length.
///
/// # Errors
/// [`RobotiqError::Timeout`], [`RobotiqError::Disconnected`], [`RobotiqError::Io`], or
/// [`RobotiqError::Frame`] when the response cannot be framed (unknown function, longer than
/// its header announces).
pub fn exchange<P: RtuPort + ?Sized>(
    port: &mut P,
    op: &'static str,
    request: &[u8],
    function: u8,
    timeout: Duration,
    buf: &mut [u8; MAX_RESPONSE_LEN],
) -> Result<usize, RobotiqError> {
    port.discard_input().map_err(|e| classify_io(op, e))?;
    port.write_all(request).map_err(|e| classify_io(op, e))?;
    port.flush().map_err(|e| classify_io(op, e))?;
    let deadline = Instant::now() + timeout;
    let mut len = 0usize;
    loop {
        let need = modbus::response_len(&buf[..len], function)
            .map_err(|source| RobotiqError::Frame { op, source })?;
        if let Some(n) = need {
            if n > MAX_RESPONSE_LEN {
                return Err(RobotiqError::Frame {
                    op,
                    source: FrameError::TooLong {
                        len: n,
                        expected: MAX_RESPONSE_LEN,
                    },
                });
            }
            if len >= n {
                if len > n {
                    return Err(RobotiqError::Frame {
                        op,
                        source: FrameError::TooLong { len, expected: n },
                    });
                }
                return Ok(n);
            }
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(RobotiqError::Timeout {
                op,
                received: len,
                timeout_ms: timeout.as_millis() as u64,
            });
        }
        port.set_read_timeout(deadline - now)
            .map_err(|e| classify_io(op, e))?;
        // Read only up to the announced length, so a following frame is not swallowed.
        let upto = need.unwrap_or(len + 1).min(MAX_RESPONSE_LEN);
        match port.read(&mut buf[len..upto]) {
            Ok(0) => {
                return Err(RobotiqError::Disconnected {
                    op,
                    message: std::format!("end of stream after {len} bytes"),
                })
            }
            Ok(k) => len += k,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => return Err(classify_io(op, e)),
        }
    }
}

/// A Robotiq 2F gripper on an [`RtuPort`].
#[derive(Debug)]
pub struct Robotiq2F<P> {
    port: P,
    cfg: RobotiqConfig,
    activated: bool,
    last_request: RobotiqRequest,
}

impl Robotiq2F<TcpStream> {
    /// Connects to a TCP endpoint that carries raw RTU frames (gateway or tool-port tunnel).
    ///
    /// # Errors
    /// [`RobotiqError::Open`] if the address does not resolve or the connection fails within
    /// `cfg.timeout` (at least 1 s).
    pub fn connect_tcp(addr: &str, cfg: RobotiqConfig) -> Result<Self, RobotiqError> {
        let open = |m: String| RobotiqError::Open {
            port: addr.to_string(),
            message: m,
        };
        let sock = addr
            .to_socket_addrs()
            .map_err(|e| open(e.to_string()))?
            .next()
            .ok_or_else(|| open("address resolves to nothing".to_string()))?;
        let stream = TcpStream::connect_timeout(&sock, cfg.timeout.max(Duration::from_secs(1)))
            .map_err(|e| open(e.to_string()))?;
        stream.set_nodelay(true).map_err(|e| open(e.to_string()))?;
        stream
            .set_write_timeout(Some(cfg.timeout.max(Duration::from_millis(10))))
            .map_err(|e| open(e.to_string()))?;
        Ok(Self::new(stream, cfg))
    }
}

impl Robotiq2F<SerialRtu> {
    /// Opens a serial device (e.g. `/dev/ttyUSB0`) at 115200 8N1.
    ///
    /// # Errors
    /// [`RobotiqError::Open`] if the device cannot be opened.
    pub fn open_serial(path: &str, cfg: RobotiqConfig) -> Result<Self, RobotiqError> {
        let port = serialport::new(path, 115_200)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(cfg.timeout)
            .open()
            .map_err(|e| RobotiqError::Open {
                port: path.to_string(),
                message: e.to_string(),
            })?;
        Ok(Self::new(SerialRtu(port), cfg))
    }
}

fn fraction_to_u8(name: &str, v: f32) -> Result<u8, RobotiqError> {
    if !v.is_finite() || !(0.0..=1.0).contains(&v) {
        return Err(RobotiqError::InvalidCommand(std::format!(
            "{name} = {v}, expected a fraction in [0, 1]"
        )));
    }
    Ok((v * 255.0).round() as u8)
}

impl<P: RtuPort> Robotiq2F<P> {
    /// A driver on `port` (taken by value). Call [`activate`](Self::activate) before moving.
    pub fn new(port: P, cfg: RobotiqConfig) -> Self {
        Self {
            port,
            cfg,
            activated: false,
            last_request: RobotiqRequest::default(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &RobotiqConfig {
        &self.cfg
    }

    /// The last request written.
    pub fn last_request(&self) -> &RobotiqRequest {
        &self.last_request
    }

    /// Gives the port back.
    pub fn into_port(self) -> P {
        self.port
    }

    /// Writes the three command registers.
    ///
    /// # Errors
    /// Transport and frame errors (see [`exchange`]).
    pub fn write_request(&mut self, req: &RobotiqRequest) -> Result<(), RobotiqError> {
        let frame = modbus::robotiq_write_frame(self.cfg.slave, req);
        let mut buf = [0u8; MAX_RESPONSE_LEN];
        let n = exchange(
            &mut self.port,
            "write",
            &frame,
            modbus::FC_WRITE_MULTIPLE,
            self.cfg.timeout,
            &mut buf,
        )?;
        modbus::parse_response(&buf[..n], &modbus::robotiq_write_expect(self.cfg.slave)).map_err(
            |source| RobotiqError::Frame {
                op: "write",
                source,
            },
        )?;
        self.last_request = *req;
        Ok(())
    }

    /// Reads and decodes the status registers (faults are *not* turned into errors here).
    ///
    /// # Errors
    /// Transport and frame errors.
    pub fn status(&mut self) -> Result<RobotiqStatus, RobotiqError> {
        let frame = modbus::robotiq_status_frame(self.cfg.slave);
        let mut buf = [0u8; MAX_RESPONSE_LEN];
        let n = exchange(
            &mut self.port,
            "status",
            &frame,
            modbus::FC_READ_INPUT,
            self.cfg.timeout,
            &mut buf,
        )?;
        modbus::parse_robotiq_status(&buf[..n], self.cfg.slave).map_err(|source| {
            RobotiqError::Frame {
                op: "status",
                source,
            }
        })
    }

    /// Clears `rACT` (resets the gripper and clears faults).
    ///
    /// # Errors
    /// Transport and frame errors.
    pub fn reset(&mut self) -> Result<(), RobotiqError> {
        self.activated = false;
        self.write_request(&RobotiqRequest::default())
    }

    /// The activation sequence: reset, set `rACT`, poll until `gSTA` = 3.
    ///
    /// # Errors
    /// [`RobotiqError::ActivationTimeout`], a fault that needs a reset, or transport errors.
    pub fn activate_blocking(&mut self) -> Result<RobotiqStatus, RobotiqError> {
        self.reset()?;
        self.write_request(&RobotiqRequest {
            activate: true,
            ..Default::default()
        })?;
        let deadline = Instant::now() + self.cfg.activation_timeout;
        loop {
            let s = self.status()?;
            if let Some(f) = s.fault() {
                if f.needs_reset() {
                    return Err(RobotiqError::Fault {
                        fault: f,
                        code: s.fault,
                    });
                }
            }
            if s.is_ready() {
                self.activated = true;
                return Ok(s);
            }
            if Instant::now() >= deadline {
                return Err(RobotiqError::ActivationTimeout(self.cfg.activation_timeout));
            }
            std::thread::sleep(self.cfg.poll_interval);
        }
    }

    /// Reads the status and adopts its activation state (a gripper activated by an earlier
    /// program stays active until power-off). Returns whether it is active.
    ///
    /// # Errors
    /// Transport and frame errors.
    pub fn refresh_activation(&mut self) -> Result<bool, RobotiqError> {
        self.activated = self.status()?.is_ready();
        Ok(self.activated)
    }

    /// Starts a move to `position` (0 open .. 255 closed) with `speed` and `force` (0..255).
    ///
    /// # Errors
    /// [`RobotiqError::NotActivated`] before [`activate_blocking`](Self::activate_blocking);
    /// transport errors.
    pub fn move_to(&mut self, position: u8, speed: u8, force: u8) -> Result<(), RobotiqError> {
        if !self.activated {
            return Err(RobotiqError::NotActivated);
        }
        self.write_request(&RobotiqRequest::go_to(position, speed, force))
    }

    /// Polls until the fingers stop (at the target or on an object), up to `timeout`.
    ///
    /// # Errors
    /// [`RobotiqError::Timeout`] if still moving at the deadline, [`RobotiqError::Fault`],
    /// transport errors.
    pub fn wait_motion(&mut self, timeout: Duration) -> Result<RobotiqStatus, RobotiqError> {
        let deadline = Instant::now() + timeout;
        loop {
            let s = self.status()?;
            if let Some(f) = s.fault() {
                return Err(RobotiqError::Fault {
                    fault: f,
                    code: s.fault,
                });
            }
            if !s.is_moving() {
                return Ok(s);
            }
            if Instant::now() >= deadline {
                return Err(RobotiqError::Timeout {
                    op: "wait_motion",
                    received: 0,
                    timeout_ms: timeout.as_millis() as u64,
                });
            }
            std::thread::sleep(self.cfg.poll_interval);
        }
    }

    /// Converts a decoded status into the generic [`GripperState`] (grasp flag = object
    /// detected while closing or opening; opening ≈ stroke · (1 − gPO/255)).
    pub fn to_gripper_state(&self, s: &RobotiqStatus) -> GripperState {
        let position = f32::from(s.position) / 255.0;
        GripperState {
            position,
            opening_m: self.cfg.stroke_m * (1.0 - position),
            grasped: s.object_detected(),
            moving: s.is_moving(),
            ready: s.is_ready(),
            fault: s.fault,
            stamp_us: 0,
        }
    }
}

impl<P: RtuPort> ErrorType for Robotiq2F<P> {
    type Error = RobotiqError;
}

impl<P: RtuPort> Gripper for Robotiq2F<P> {
    /// Activates only a gripper whose status says it is not active: the activation sequence
    /// starts with a reset, which opens the fingers and drops a held object.
    fn activate(&mut self) -> Result<(), RobotiqError> {
        if self.refresh_activation()? {
            return Ok(());
        }
        self.activate_blocking().map(|_| ())
    }

    fn command(&mut self, cmd: &GripperCommand) -> Result<(), RobotiqError> {
        let p = fraction_to_u8("position", cmd.position)?;
        let v = fraction_to_u8("speed", cmd.speed)?;
        let f = fraction_to_u8("force", cmd.force)?;
        self.move_to(p, v, f)
    }

    /// # Errors
    /// [`RobotiqError::Fault`] whenever `gFLT` ≠ 0, transport and frame errors.
    fn state(&mut self) -> Result<GripperState, RobotiqError> {
        let s = self.status()?;
        if let Some(f) = s.fault() {
            return Err(RobotiqError::Fault {
                fault: f,
                code: s.fault,
            });
        }
        Ok(self.to_gripper_state(&s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An in-memory port: answers are queued byte chunks; an empty queue times out.
    struct Scripted {
        answers: std::collections::VecDeque<std::vec::Vec<u8>>,
        written: std::vec::Vec<u8>,
        eof: bool,
    }

    impl Read for Scripted {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            match self.answers.front_mut() {
                Some(a) => {
                    let k = a.len().min(buf.len());
                    buf[..k].copy_from_slice(&a[..k]);
                    a.drain(..k);
                    if a.is_empty() {
                        self.answers.pop_front();
                    }
                    Ok(k)
                }
                None if self.eof => Ok(0),
                None => Err(io::Error::new(io::ErrorKind::TimedOut, "scripted timeout")),
            }
        }
    }
    impl Write for Scripted {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.written.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }
    impl RtuPort for Scripted {
        fn set_read_timeout(&mut self, _: Duration) -> io::Result<()> {
            Ok(())
        }
        fn discard_input(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn port(answers: &[&[u8]], eof: bool) -> Scripted {
        Scripted {
            answers: answers.iter().map(|a| a.to_vec()).collect(),
            written: std::vec::Vec::new(),
            eof,
        }
    }

    #[test]
    fn manual_ack_in_two_chunks() {
        let ack = [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x01, 0x30];
        let mut g = Robotiq2F::new(
            port(&[&ack[..3], &ack[3..]], false),
            RobotiqConfig::default(),
        );
        g.reset().unwrap();
        assert_eq!(
            g.port.written,
            [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06, 0, 0, 0, 0, 0, 0, 0x73, 0x30]
        );
        assert!(matches!(
            g.move_to(1, 2, 3),
            Err(RobotiqError::NotActivated)
        ));
    }

    #[test]
    fn eof_timeout_and_trailing_bytes() {
        let mut g = Robotiq2F::new(port(&[&[0x09, 0x04]], true), RobotiqConfig::default());
        let e = g.status().unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
        let cfg = RobotiqConfig {
            timeout: Duration::from_millis(20),
            ..Default::default()
        };
        let mut g = Robotiq2F::new(port(&[&[0x09, 0x04, 0x06]], false), cfg);
        let e = g.status().unwrap_err();
        assert!(
            matches!(e, RobotiqError::Timeout { received: 3, .. }),
            "{e}"
        );
        let mut g = Robotiq2F::new(port(&[&[0x09, 0x2B, 0, 0, 0]], false), cfg);
        assert_eq!(g.status().unwrap_err().kind(), ErrorKind::Protocol);
    }

    #[test]
    fn command_validation() {
        let mut g = Robotiq2F::new(port(&[], false), RobotiqConfig::default());
        g.activated = true;
        let bad = GripperCommand {
            position: f32::NAN,
            ..GripperCommand::close()
        };
        assert_eq!(
            g.command(&bad).unwrap_err().kind(),
            ErrorKind::InvalidCommand
        );
    }
}
