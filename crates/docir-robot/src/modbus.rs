//! A small Modbus RTU frame codec and the Robotiq 2F register layout (`no_std`, no allocation).
//!
//! Only what a Robotiq 2F gripper needs: function 16 (write multiple registers), 4 (read input
//! registers) and 3 (read holding registers, which the gripper answers the same way), and
//! exception responses. The parser never panics: every malformed frame is a [`FrameError`].
//!
//! ```
//! use docir_robot::modbus::{self, RobotiqRequest};
//! // The manual's activation request: clear rACT, everything else zero.
//! let frame = modbus::robotiq_write_frame(9, &RobotiqRequest::default());
//! assert_eq!(frame, [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06, 0, 0, 0, 0, 0, 0, 0x73, 0x30]);
//! ```

/// Robotiq's default Modbus slave id.
pub const ROBOTIQ_SLAVE_ID: u8 = 9;
/// First output (command) register of a Robotiq 2F.
pub const ROBOTIQ_ACTION_REGISTER: u16 = 0x03E8;
/// First input (status) register of a Robotiq 2F.
pub const ROBOTIQ_STATUS_REGISTER: u16 = 0x07D0;
/// Function code: read holding registers.
pub const FC_READ_HOLDING: u8 = 0x03;
/// Function code: read input registers.
pub const FC_READ_INPUT: u8 = 0x04;
/// Function code: write multiple registers.
pub const FC_WRITE_MULTIPLE: u8 = 0x10;
/// Longest response this codec accepts (slave + fc + count + 250 data + CRC).
pub const MAX_RESPONSE_LEN: usize = 255;
/// Length of a request writing the three Robotiq command registers.
pub const ROBOTIQ_WRITE_LEN: usize = 15;
/// Length of a read request.
pub const READ_REQUEST_LEN: usize = 8;

/// A malformed or unexpected frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// Fewer bytes than the frame needs.
    #[error("frame too short: {len} bytes, need {need}")]
    TooShort {
        /// Bytes received.
        len: usize,
        /// Bytes this frame type needs.
        need: usize,
    },
    /// More bytes than the frame announces.
    #[error("frame too long: {len} bytes, expected {expected}")]
    TooLong {
        /// Bytes received.
        len: usize,
        /// Bytes this frame type has.
        expected: usize,
    },
    /// The CRC does not match the frame's contents.
    #[error("bad CRC: computed {computed:#06x}, frame has {received:#06x}")]
    BadCrc {
        /// CRC of the bytes received.
        computed: u16,
        /// CRC in the frame.
        received: u16,
    },
    /// The answer came from another slave.
    #[error("response from slave {got}, expected slave {expected}")]
    WrongSlave {
        /// The slave we addressed.
        expected: u8,
        /// The slave in the response.
        got: u8,
    },
    /// The answer is for another function.
    #[error("response function {got:#04x}, expected {expected:#04x}")]
    WrongFunction {
        /// The function we sent.
        expected: u8,
        /// The function in the response.
        got: u8,
    },
    /// The device answered with a Modbus exception.
    #[error("modbus exception {code:#04x} ({}) for function {function:#04x}", exception_name(*.code))]
    Exception {
        /// The function that failed (without the 0x80 bit).
        function: u8,
        /// The exception code (1 illegal function, 2 illegal address, 3 illegal value, 4 device
        /// failure, 6 busy, ...).
        code: u8,
    },
    /// A read response's byte count does not match the registers asked for.
    #[error("response has {got} data bytes, expected {expected}")]
    BadByteCount {
        /// Bytes asked for (2 per register).
        expected: usize,
        /// Byte count in the response.
        got: usize,
    },
    /// A write acknowledgement echoes another address or count.
    #[error("write echo mismatch: address {address:#06x} count {count}")]
    EchoMismatch {
        /// Echoed start address.
        address: u16,
        /// Echoed register count.
        count: u16,
    },
    /// The caller's output buffer is too small, or the request is not encodable.
    #[error("cannot encode request: {0}")]
    Encode(&'static str),
}

/// A human name for a Modbus exception code.
pub const fn exception_name(code: u8) -> &'static str {
    match code {
        1 => "illegal function",
        2 => "illegal data address",
        3 => "illegal data value",
        4 => "server device failure",
        5 => "acknowledge",
        6 => "server device busy",
        8 => "memory parity error",
        10 => "gateway path unavailable",
        11 => "gateway target failed to respond",
        _ => "unknown exception",
    }
}

/// CRC-16/MODBUS (reflected polynomial 0xA001, initial value 0xFFFF). On the wire the low
/// byte goes first.
pub fn crc16(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= u16::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xA001
            } else {
                crc >> 1
            };
        }
    }
    crc
}

fn put_crc(frame: &mut [u8], body_len: usize) {
    let c = crc16(&frame[..body_len]);
    frame[body_len] = (c & 0xFF) as u8;
    frame[body_len + 1] = (c >> 8) as u8;
}

/// Encodes a write-multiple-registers (FC 16) request into `out`; returns its length.
///
/// # Errors
/// [`FrameError::Encode`] if `data` is empty, odd, longer than 246 bytes, or `out` is short.
pub fn encode_write_multiple(
    slave: u8,
    address: u16,
    data: &[u8],
    out: &mut [u8],
) -> Result<usize, FrameError> {
    if data.is_empty() || !data.len().is_multiple_of(2) || data.len() > 246 {
        return Err(FrameError::Encode(
            "register data must be 2..=246 bytes, even",
        ));
    }
    let len = 7 + data.len() + 2;
    if out.len() < len {
        return Err(FrameError::Encode("output buffer too small"));
    }
    let count = (data.len() / 2) as u16;
    out[0] = slave;
    out[1] = FC_WRITE_MULTIPLE;
    out[2..4].copy_from_slice(&address.to_be_bytes());
    out[4..6].copy_from_slice(&count.to_be_bytes());
    out[6] = data.len() as u8;
    out[7..7 + data.len()].copy_from_slice(data);
    put_crc(out, 7 + data.len());
    Ok(len)
}

/// Encodes a read request (FC 3 or 4) for `count` registers from `address`.
pub fn encode_read(slave: u8, function: u8, address: u16, count: u16) -> [u8; READ_REQUEST_LEN] {
    let mut f = [0u8; READ_REQUEST_LEN];
    f[0] = slave;
    f[1] = function;
    f[2..4].copy_from_slice(&address.to_be_bytes());
    f[4..6].copy_from_slice(&count.to_be_bytes());
    put_crc(&mut f, 6);
    f
}

/// What a response must answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Expect {
    /// The slave addressed.
    pub slave: u8,
    /// The function sent.
    pub function: u8,
    /// Start register sent.
    pub address: u16,
    /// Number of registers sent or asked for.
    pub count: u16,
}

/// A well-formed, matching response.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Response<'a> {
    /// FC 16 acknowledgement.
    WriteAck,
    /// FC 3/4 register data (big-endian, 2 bytes per register).
    Registers(&'a [u8]),
}

/// How many bytes the response that starts with `head` has in total, or `None` if more
/// header bytes are needed to tell (a transport reads this many before calling
/// [`parse_response`]).
///
/// # Errors
/// [`FrameError::WrongFunction`] for a function this codec does not know (the transport
/// cannot frame it).
pub fn response_len(head: &[u8], function: u8) -> Result<Option<usize>, FrameError> {
    let Some(&fc) = head.get(1) else {
        return Ok(None);
    };
    if fc & 0x80 != 0 {
        return Ok(Some(5));
    }
    match fc {
        FC_WRITE_MULTIPLE => Ok(Some(8)),
        FC_READ_INPUT | FC_READ_HOLDING => Ok(head.get(2).map(|&n| 3 + usize::from(n) + 2)),
        got => Err(FrameError::WrongFunction {
            expected: function,
            got,
        }),
    }
}

/// Checks `frame` (one complete response, CRC included) against `expect`.
///
/// Checks run in this order: length ≥ 5, CRC, slave id, exception, function, length for the
/// function, contents. Never panics.
///
/// # Errors
/// Any [`FrameError`] except `Encode`.
pub fn parse_response<'a>(frame: &'a [u8], expect: &Expect) -> Result<Response<'a>, FrameError> {
    if frame.len() < 5 {
        return Err(FrameError::TooShort {
            len: frame.len(),
            need: 5,
        });
    }
    if frame.len() > MAX_RESPONSE_LEN {
        return Err(FrameError::TooLong {
            len: frame.len(),
            expected: MAX_RESPONSE_LEN,
        });
    }
    let body = frame.len() - 2;
    let computed = crc16(&frame[..body]);
    let received = u16::from(frame[body]) | (u16::from(frame[body + 1]) << 8);
    if computed != received {
        return Err(FrameError::BadCrc { computed, received });
    }
    if frame[0] != expect.slave {
        return Err(FrameError::WrongSlave {
            expected: expect.slave,
            got: frame[0],
        });
    }
    let fc = frame[1];
    if fc == expect.function | 0x80 {
        if frame.len() != 5 {
            return Err(FrameError::TooLong {
                len: frame.len(),
                expected: 5,
            });
        }
        return Err(FrameError::Exception {
            function: expect.function,
            code: frame[2],
        });
    }
    if fc != expect.function {
        return Err(FrameError::WrongFunction {
            expected: expect.function,
            got: fc,
        });
    }
    let check_len = |expected: usize| {
        if frame.len() < expected {
            Err(FrameError::TooShort {
                len: frame.len(),
                need: expected,
            })
        } else if frame.len() > expected {
            Err(FrameError::TooLong {
                len: frame.len(),
                expected,
            })
        } else {
            Ok(())
        }
    };
    match fc {
        FC_WRITE_MULTIPLE => {
            check_len(8)?;
            let address = u16::from_be_bytes([frame[2], frame[3]]);
            let count = u16::from_be_bytes([frame[4], frame[5]]);
            if address != expect.address || count != expect.count {
                return Err(FrameError::EchoMismatch { address, count });
            }
            Ok(Response::WriteAck)
        }
        FC_READ_INPUT | FC_READ_HOLDING => {
            let n = usize::from(frame[2]);
            let want = 2 * usize::from(expect.count);
            if n != want {
                return Err(FrameError::BadByteCount {
                    expected: want,
                    got: n,
                });
            }
            check_len(3 + n + 2)?;
            Ok(Response::Registers(&frame[3..3 + n]))
        }
        got => Err(FrameError::WrongFunction {
            expected: expect.function,
            got,
        }),
    }
}

// ------------------------------------------------------------------ Robotiq 2F registers

/// The six command bytes of a Robotiq 2F (registers 0x03E8..0x03EA).
///
/// Byte 0 is the action request (`rACT` bit 0, `rGTO` bit 3, `rATR` bit 4, `rARD` bit 5),
/// bytes 1–2 are reserved, then position `rPR` (0 open .. 255 closed), speed `rSP`, force `rFR`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RobotiqRequest {
    /// `rACT`: 1 activates, 0 resets (clears faults).
    pub activate: bool,
    /// `rGTO`: move to the requested position.
    pub go_to: bool,
    /// `rATR`: automatic release (emergency, slow open ignoring the other bits).
    pub auto_release: bool,
    /// `rARD`: automatic release direction, true = open.
    pub auto_release_open: bool,
    /// `rPR`: 0x00 fully open .. 0xFF fully closed.
    pub position: u8,
    /// `rSP`: 0x00 slowest .. 0xFF fastest.
    pub speed: u8,
    /// `rFR`: 0x00 lowest force .. 0xFF highest.
    pub force: u8,
}

impl RobotiqRequest {
    /// An activated go-to request.
    pub const fn go_to(position: u8, speed: u8, force: u8) -> Self {
        Self {
            activate: true,
            go_to: true,
            auto_release: false,
            auto_release_open: false,
            position,
            speed,
            force,
        }
    }

    /// The register bytes.
    pub const fn to_bytes(&self) -> [u8; 6] {
        let action = (self.activate as u8)
            | ((self.go_to as u8) << 3)
            | ((self.auto_release as u8) << 4)
            | ((self.auto_release_open as u8) << 5);
        [action, 0, 0, self.position, self.speed, self.force]
    }
}

/// `gSTA`: activation status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActivationStatus {
    /// 0: gripper is in reset (or automatic release) state.
    Reset,
    /// 1: activation in progress.
    InProgress,
    /// 2: not used.
    Unused,
    /// 3: activation complete.
    Complete,
}

/// `gOBJ`: object detection (meaningful only while `gGTO` = 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectStatus {
    /// 0: fingers in motion towards the requested position, no object detected.
    Moving,
    /// 1: fingers stopped on an object while opening.
    ContactOpening,
    /// 2: fingers stopped on an object while closing (a grasp).
    ContactClosing,
    /// 3: fingers at the requested position, no object detected (or object lost).
    AtTarget,
}

/// The decoded status registers (0x07D0..0x07D2) of a Robotiq 2F.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RobotiqStatus {
    /// `gACT`: activation echo.
    pub activated: bool,
    /// `gGTO`: go-to echo.
    pub go_to: bool,
    /// `gSTA`.
    pub activation: ActivationStatus,
    /// `gOBJ`.
    pub object: ObjectStatus,
    /// `gFLT`: fault code (low nibble of byte 2), 0 = none.
    pub fault: u8,
    /// `kFLT`: controller-specific fault nibble (high nibble of byte 2).
    pub controller_fault: u8,
    /// `gPR`: echo of the requested position.
    pub requested_position: u8,
    /// `gPO`: measured position, 0 open .. 255 closed.
    pub position: u8,
    /// `gCU`: motor current, ≈ 10 mA per count.
    pub current: u8,
}

impl RobotiqStatus {
    /// Decodes the six status bytes.
    pub const fn from_bytes(b: &[u8; 6]) -> Self {
        let s = b[0];
        Self {
            activated: s & 0x01 != 0,
            go_to: s & 0x08 != 0,
            activation: match (s >> 4) & 0x03 {
                0 => ActivationStatus::Reset,
                1 => ActivationStatus::InProgress,
                2 => ActivationStatus::Unused,
                _ => ActivationStatus::Complete,
            },
            object: match (s >> 6) & 0x03 {
                0 => ObjectStatus::Moving,
                1 => ObjectStatus::ContactOpening,
                2 => ObjectStatus::ContactClosing,
                _ => ObjectStatus::AtTarget,
            },
            fault: b[2] & 0x0F,
            controller_fault: b[2] >> 4,
            requested_position: b[3],
            position: b[4],
            current: b[5],
        }
    }

    /// Encodes back into the six status bytes (what a gripper would send; used by tests and
    /// loopback responders).
    pub const fn to_bytes(&self) -> [u8; 6] {
        let sta = match self.activation {
            ActivationStatus::Reset => 0,
            ActivationStatus::InProgress => 1,
            ActivationStatus::Unused => 2,
            ActivationStatus::Complete => 3,
        };
        let obj = match self.object {
            ObjectStatus::Moving => 0,
            ObjectStatus::ContactOpening => 1,
            ObjectStatus::ContactClosing => 2,
            ObjectStatus::AtTarget => 3,
        };
        let s = (self.activated as u8) | ((self.go_to as u8) << 3) | (sta << 4) | (obj << 6);
        [
            s,
            0,
            (self.controller_fault << 4) | (self.fault & 0x0F),
            self.requested_position,
            self.position,
            self.current,
        ]
    }

    /// Whether activation is complete.
    pub const fn is_ready(&self) -> bool {
        self.activated && matches!(self.activation, ActivationStatus::Complete)
    }

    /// Whether the fingers stopped on an object (either direction): the grasp flag.
    pub const fn object_detected(&self) -> bool {
        matches!(
            self.object,
            ObjectStatus::ContactClosing | ObjectStatus::ContactOpening
        )
    }

    /// Whether the fingers are still moving towards the request.
    pub const fn is_moving(&self) -> bool {
        self.go_to && matches!(self.object, ObjectStatus::Moving)
    }

    /// The fault as a typed value, `None` when there is none.
    pub const fn fault(&self) -> Option<RobotiqFault> {
        RobotiqFault::from_code(self.fault)
    }
}

/// `gFLT` fault codes of a Robotiq 2F (from the manual's status table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum RobotiqFault {
    /// 0x05: action delayed, the activation must complete first.
    ActionDelayed,
    /// 0x07: the activation bit must be set before an action.
    NotActivated,
    /// 0x08: maximum operating temperature exceeded; wait for cool-down.
    OverTemperature,
    /// 0x09: no communication for at least 1 s.
    NoCommunication,
    /// 0x0A: under minimum operating voltage.
    UnderVoltage,
    /// 0x0B: automatic release in progress.
    AutoReleaseInProgress,
    /// 0x0C: internal fault; contact support.
    InternalFault,
    /// 0x0D: activation fault; check for interference.
    ActivationFault,
    /// 0x0E: overcurrent triggered.
    Overcurrent,
    /// 0x0F: automatic release completed.
    AutoReleaseCompleted,
    /// Any other non-zero code.
    Unknown(u8),
}

impl RobotiqFault {
    /// Decodes a `gFLT` nibble; 0 is `None`.
    pub const fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => return None,
            0x05 => Self::ActionDelayed,
            0x07 => Self::NotActivated,
            0x08 => Self::OverTemperature,
            0x09 => Self::NoCommunication,
            0x0A => Self::UnderVoltage,
            0x0B => Self::AutoReleaseInProgress,
            0x0C => Self::InternalFault,
            0x0D => Self::ActivationFault,
            0x0E => Self::Overcurrent,
            0x0F => Self::AutoReleaseCompleted,
            c => Self::Unknown(c),
        })
    }

    /// Priority faults (0x05, 0x07) clear by themselves once activation completes; the others
    /// need a reset (`rACT` 0 then 1).
    pub const fn needs_reset(&self) -> bool {
        !matches!(self, Self::ActionDelayed | Self::NotActivated)
    }
}

impl core::fmt::Display for RobotiqFault {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::ActionDelayed => f.write_str("action delayed: activation must complete first"),
            Self::NotActivated => f.write_str("activation bit must be set before an action"),
            Self::OverTemperature => f.write_str("maximum operating temperature exceeded"),
            Self::NoCommunication => f.write_str("no communication for at least 1 s"),
            Self::UnderVoltage => f.write_str("under minimum operating voltage"),
            Self::AutoReleaseInProgress => f.write_str("automatic release in progress"),
            Self::InternalFault => f.write_str("internal fault"),
            Self::ActivationFault => f.write_str("activation fault, check for interference"),
            Self::Overcurrent => f.write_str("overcurrent"),
            Self::AutoReleaseCompleted => f.write_str("automatic release completed"),
            Self::Unknown(c) => write!(f, "unknown fault {c:#04x}"),
        }
    }
}

/// The FC 16 frame writing `req` to the command registers of `slave`.
pub fn robotiq_write_frame(slave: u8, req: &RobotiqRequest) -> [u8; ROBOTIQ_WRITE_LEN] {
    let mut f = [0u8; ROBOTIQ_WRITE_LEN];
    let data = req.to_bytes();
    f[0] = slave;
    f[1] = FC_WRITE_MULTIPLE;
    f[2..4].copy_from_slice(&ROBOTIQ_ACTION_REGISTER.to_be_bytes());
    f[4..6].copy_from_slice(&3u16.to_be_bytes());
    f[6] = 6;
    f[7..13].copy_from_slice(&data);
    put_crc(&mut f, 13);
    f
}

/// The FC 4 frame reading the three status registers of `slave`.
pub fn robotiq_status_frame(slave: u8) -> [u8; READ_REQUEST_LEN] {
    encode_read(slave, FC_READ_INPUT, ROBOTIQ_STATUS_REGISTER, 3)
}

/// What the answer to [`robotiq_write_frame`] must match.
pub const fn robotiq_write_expect(slave: u8) -> Expect {
    Expect {
        slave,
        function: FC_WRITE_MULTIPLE,
        address: ROBOTIQ_ACTION_REGISTER,
        count: 3,
    }
}

/// What the answer to [`robotiq_status_frame`] must match.
pub const fn robotiq_status_expect(slave: u8) -> Expect {
    Expect {
        slave,
        function: FC_READ_INPUT,
        address: ROBOTIQ_STATUS_REGISTER,
        count: 3,
    }
}

/// Parses a status read response into a [`RobotiqStatus`].
///
/// # Errors
/// Any [`FrameError`] from [`parse_response`].
pub fn parse_robotiq_status(frame: &[u8], slave: u8) -> Result<RobotiqStatus, FrameError> {
    match parse_response(frame, &robotiq_status_expect(slave))? {
        Response::Registers(d) if d.len() == 6 => {
            let mut b = [0u8; 6];
            b.copy_from_slice(d);
            Ok(RobotiqStatus::from_bytes(&b))
        }
        Response::Registers(d) => Err(FrameError::BadByteCount {
            expected: 6,
            got: d.len(),
        }),
        Response::WriteAck => Err(FrameError::WrongFunction {
            expected: FC_READ_INPUT,
            got: FC_WRITE_MULTIPLE,
        }),
    }
}

/// Builds a response frame into `out` (for loopback responders and tests): FC 3/4 with `data`,
/// or FC 16 acknowledging `expect`. Returns its length.
///
/// # Errors
/// [`FrameError::Encode`] if `out` is too small or `data` is longer than 250 bytes.
pub fn encode_response(expect: &Expect, data: &[u8], out: &mut [u8]) -> Result<usize, FrameError> {
    if expect.function == FC_WRITE_MULTIPLE {
        if out.len() < 8 {
            return Err(FrameError::Encode("output buffer too small"));
        }
        out[0] = expect.slave;
        out[1] = FC_WRITE_MULTIPLE;
        out[2..4].copy_from_slice(&expect.address.to_be_bytes());
        out[4..6].copy_from_slice(&expect.count.to_be_bytes());
        put_crc(out, 6);
        return Ok(8);
    }
    if data.len() > 250 {
        return Err(FrameError::Encode(
            "read response data longer than 250 bytes",
        ));
    }
    let len = 3 + data.len() + 2;
    if out.len() < len {
        return Err(FrameError::Encode("output buffer too small"));
    }
    out[0] = expect.slave;
    out[1] = expect.function;
    out[2] = data.len() as u8;
    out[3..3 + data.len()].copy_from_slice(data);
    put_crc(out, 3 + data.len());
    Ok(len)
}

/// Builds an exception response (`function | 0x80`, `code`).
pub fn encode_exception(slave: u8, function: u8, code: u8) -> [u8; 5] {
    let mut f = [slave, function | 0x80, code, 0, 0];
    put_crc(&mut f, 3);
    f
}

/// Runs every parser of this module on arbitrary bytes (the fuzz target's body, also replayed
/// over the seed corpus in the tests). The first byte picks what the frame is expected to
/// answer; the rest is the frame. Returns how many parses succeeded.
#[doc(hidden)]
pub fn exercise_parsers(data: &[u8]) -> usize {
    let Some((&sel, frame)) = data.split_first() else {
        return 0;
    };
    let expect = match sel % 4 {
        0 => robotiq_status_expect(ROBOTIQ_SLAVE_ID),
        1 => robotiq_write_expect(ROBOTIQ_SLAVE_ID),
        2 => Expect {
            slave: ROBOTIQ_SLAVE_ID,
            function: FC_READ_HOLDING,
            address: ROBOTIQ_STATUS_REGISTER,
            count: u16::from(sel >> 2),
        },
        _ => Expect {
            slave: sel,
            function: sel.rotate_left(3),
            address: u16::from(sel) << 8,
            count: u16::from(sel),
        },
    };
    let mut ok = 0;
    if let Ok(r) = parse_response(frame, &expect) {
        if let Response::Registers(d) = r {
            // Data always lies inside the frame, 2 bytes per register asked for.
            assert_eq!(d.len(), 2 * usize::from(expect.count));
        }
        ok += 1;
    }
    if parse_robotiq_status(frame, ROBOTIQ_SLAVE_ID).is_ok() {
        ok += 1;
    }
    for cut in 0..frame.len().min(4) {
        if let Ok(Some(n)) = response_len(&frame[..cut], expect.function) {
            assert!(n >= 5);
        }
    }
    ok
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_known_vector() {
        // The standard CRC-16/MODBUS check value.
        assert_eq!(crc16(b"123456789"), 0x4B37);
    }

    #[test]
    fn manual_activation_examples() {
        let clear = robotiq_write_frame(9, &RobotiqRequest::default());
        assert_eq!(
            clear,
            [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06, 0, 0, 0, 0, 0, 0, 0x73, 0x30]
        );
        let act = robotiq_write_frame(
            9,
            &RobotiqRequest {
                activate: true,
                ..Default::default()
            },
        );
        assert_eq!(
            act,
            [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06, 0x01, 0, 0, 0, 0, 0, 0x72, 0xE1]
        );
        let close = robotiq_write_frame(9, &RobotiqRequest::go_to(0xFF, 0xFF, 0xFF));
        assert_eq!(
            close,
            [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x06, 0x09, 0, 0, 0xFF, 0xFF, 0xFF, 0x42, 0x29]
        );
    }

    #[test]
    fn manual_status_read_example() {
        assert_eq!(
            robotiq_status_frame(9),
            [0x09, 0x04, 0x07, 0xD0, 0x00, 0x03, 0xB1, 0xCE]
        );
    }

    #[test]
    fn manual_write_ack_parses() {
        let ack = [0x09, 0x10, 0x03, 0xE8, 0x00, 0x03, 0x01, 0x30];
        assert_eq!(
            parse_response(&ack, &robotiq_write_expect(9)),
            Ok(Response::WriteAck)
        );
        let mut built = [0u8; 8];
        assert_eq!(
            encode_response(&robotiq_write_expect(9), &[], &mut built),
            Ok(8)
        );
        assert_eq!(built, ack);
    }

    #[test]
    fn status_roundtrip_and_decode() {
        // Activated, go-to, activation complete, object detected while closing.
        let bytes = [0xB9, 0x00, 0x00, 0xFF, 0xBD, 0x03];
        let s = RobotiqStatus::from_bytes(&bytes);
        assert!(s.is_ready() && s.go_to && s.object_detected() && !s.is_moving());
        assert_eq!(s.object, ObjectStatus::ContactClosing);
        assert_eq!(s.position, 0xBD);
        assert_eq!(s.to_bytes(), bytes);
        let mut frame = [0u8; 11];
        let n = encode_response(&robotiq_status_expect(9), &bytes, &mut frame).unwrap();
        assert_eq!(n, 11);
        assert_eq!(&frame[..3], &[0x09, 0x04, 0x06]);
        assert_eq!(parse_robotiq_status(&frame, 9), Ok(s));
        assert_eq!(response_len(&frame[..3], FC_READ_INPUT), Ok(Some(11)));
        assert_eq!(response_len(&frame[..2], FC_READ_INPUT), Ok(None));
    }

    #[test]
    fn malformed_frames_are_errors() {
        let e = robotiq_status_expect(9);
        let mut ok = [0u8; 11];
        encode_response(&e, &[0x31, 0, 0, 0, 0, 0], &mut ok).unwrap();
        let mut bad = ok;
        bad[5] ^= 1;
        assert!(matches!(
            parse_response(&bad, &e),
            Err(FrameError::BadCrc { .. })
        ));
        let mut other = ok;
        other[0] = 8;
        put_crc(&mut other, 9);
        assert_eq!(
            parse_response(&other, &e),
            Err(FrameError::WrongSlave {
                expected: 9,
                got: 8
            })
        );
        let ex = encode_exception(9, FC_READ_INPUT, 2);
        assert_eq!(
            parse_response(&ex, &e),
            Err(FrameError::Exception {
                function: 4,
                code: 2
            })
        );
        assert_eq!(response_len(&ex[..2], FC_READ_INPUT), Ok(Some(5)));
        assert!(matches!(
            parse_response(&ok[..4], &e),
            Err(FrameError::TooShort { .. })
        ));
        // Too few registers announced (and a CRC that matches it).
        let mut short = [0u8; 9];
        encode_response(&e, &[0, 0, 0, 0], &mut short).unwrap();
        assert_eq!(
            parse_response(&short, &e),
            Err(FrameError::BadByteCount {
                expected: 6,
                got: 4
            })
        );
        // Write ack echoing the wrong address.
        let mut ack = [0x09, 0x10, 0x03, 0xE9, 0x00, 0x03, 0, 0];
        put_crc(&mut ack, 6);
        assert!(matches!(
            parse_response(&ack, &robotiq_write_expect(9)),
            Err(FrameError::EchoMismatch { .. })
        ));
        assert!(format!(
            "{}",
            FrameError::Exception {
                function: 4,
                code: 2
            }
        )
        .contains("illegal data address"));
    }

    #[test]
    fn fault_codes() {
        assert_eq!(RobotiqFault::from_code(0), None);
        assert_eq!(
            RobotiqFault::from_code(0x0E),
            Some(RobotiqFault::Overcurrent)
        );
        assert!(!RobotiqFault::NotActivated.needs_reset());
        assert!(RobotiqFault::Overcurrent.needs_reset());
    }
}
