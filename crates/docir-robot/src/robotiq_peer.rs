//! A Robotiq 2F gripper's side of the wire, for tests and rehearsals without a gripper: its
//! register model (activation, finger motion, object detection, faults) and a Modbus RTU
//! responder over TCP that serves it, as a gripper behind an RTU-over-TCP gateway would.
//!
//! The model is stepped per status read (fingers move [`RegisterModel::counts_per_read`]
//! counts each time the status is read while a motion runs), so tests are deterministic
//! whatever the machine's speed.

use core::sync::atomic::{AtomicBool, Ordering};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::vec::Vec;

use crate::modbus::{self, ActivationStatus, ObjectStatus, RobotiqStatus};

/// The gripper's registers and motion.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RegisterModel {
    /// `rACT` as last written.
    pub activated: bool,
    /// Status reads since activation was requested (activation completes after 2).
    pub activation_polls: u32,
    /// `rGTO` as last written.
    pub go_to: bool,
    /// Requested position, 0 open .. 255 closed.
    pub target: u8,
    /// Finger position, 0 open .. 255 closed.
    pub position: u8,
    /// An object between the fingers stops a closing motion at this position.
    pub object_at: Option<u8>,
    /// The fault code `gFLT` reported (0: none); cleared by a reset (`rACT` = 0).
    pub fault: u8,
    /// Finger travel per status read while moving, counts.
    pub counts_per_read: u8,
    /// Activation requests (rising edges of `rACT`) seen: a reset drops a held object.
    pub activations: u32,
}

impl RegisterModel {
    /// A gripper powered on, not activated, open, with an object at `object_at` (if any).
    pub fn new(object_at: Option<u8>) -> Self {
        Self {
            activated: false,
            activation_polls: 0,
            go_to: false,
            target: 0,
            position: 0,
            object_at,
            fault: 0,
            counts_per_read: 40,
            activations: 0,
        }
    }

    /// Applies a write of the output registers (`rACT`/`rGTO` byte, …, position, speed,
    /// force).
    pub fn write(&mut self, regs: &[u8]) {
        let Some(&first) = regs.first() else {
            return;
        };
        let act = first & 1 != 0;
        if act && !self.activated {
            self.activation_polls = 0;
            self.activations += 1;
        }
        if !act {
            // A reset opens the fingers: whatever was held drops.
            self.fault = 0;
            self.position = 0;
            self.target = 0;
        }
        self.activated = act;
        self.go_to = first & 0x08 != 0;
        if let Some(&t) = regs.get(3) {
            self.target = t;
        }
    }

    /// One status read: activation advances, fingers move towards the target.
    pub fn status(&mut self) -> RobotiqStatus {
        let activation = if !self.activated {
            ActivationStatus::Reset
        } else if self.activation_polls < 2 {
            self.activation_polls += 1;
            ActivationStatus::InProgress
        } else {
            ActivationStatus::Complete
        };
        let mut object = ObjectStatus::AtTarget;
        if self.go_to && activation == ActivationStatus::Complete {
            let stop = match self.object_at {
                Some(o) if self.target > o => o,
                _ => self.target,
            };
            let step = self.counts_per_read;
            if self.position < stop {
                self.position = self.position.saturating_add(step).min(stop);
            } else if self.position > stop {
                self.position = self.position.saturating_sub(step).max(stop);
            }
            object = if self.position != stop {
                ObjectStatus::Moving
            } else if stop != self.target {
                ObjectStatus::ContactClosing
            } else {
                ObjectStatus::AtTarget
            };
        }
        RobotiqStatus {
            activated: self.activated,
            go_to: self.go_to,
            activation,
            object,
            fault: self.fault,
            controller_fault: 0,
            requested_position: self.target,
            position: self.position,
            current: 0,
        }
    }

    /// The RTU response to one request frame, `None` for a frame it does not answer.
    pub fn respond(&mut self, req: &[u8]) -> Option<Vec<u8>> {
        if req.len() < 4 {
            return None;
        }
        let fc = req[1];
        let mut out = [0u8; 64];
        let len = if fc == 0x10 {
            let expect = modbus::robotiq_write_expect(req[0]);
            self.write(req.get(7..req.len() - 2).unwrap_or(&[]));
            modbus::encode_response(&expect, &[], &mut out).ok()?
        } else {
            let expect = modbus::robotiq_status_expect(req[0]);
            let data = self.status().to_bytes();
            modbus::encode_response(&expect, &data, &mut out).ok()?
        };
        Some(out[..len].to_vec())
    }
}

/// Reads one request frame (FC 16: 7 + n + 2 bytes; FC 3/4: 8 bytes); `None` at EOF or on
/// a read error.
pub fn read_request(s: &mut impl Read) -> Option<Vec<u8>> {
    let mut frame = std::vec![0u8; 2];
    s.read_exact(&mut frame).ok()?;
    let total = if frame[1] == 0x10 {
        frame.resize(7, 0);
        s.read_exact(&mut frame[2..7]).ok()?;
        7 + usize::from(frame[6]) + 2
    } else {
        8
    };
    let mut rest = std::vec![0u8; total.saturating_sub(frame.len())];
    s.read_exact(&mut rest).ok()?;
    frame.extend_from_slice(&rest);
    Some(frame)
}

/// A simulated gripper served on a TCP port, one connection after another (a program that
/// reconnects finds the gripper as it left it: activated, holding).
#[derive(Debug)]
pub struct RobotiqPeer {
    addr: String,
    model: Arc<Mutex<RegisterModel>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl RobotiqPeer {
    /// Serves `model` on `127.0.0.1` at a free port.
    ///
    /// # Errors
    /// The listener cannot be bound.
    pub fn spawn(model: RegisterModel) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?.to_string();
        let model = Arc::new(Mutex::new(model));
        let stop = Arc::new(AtomicBool::new(false));
        let (m, st) = (Arc::clone(&model), Arc::clone(&stop));
        let thread = std::thread::spawn(move || {
            while !st.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((s, _)) => serve(s, &m, &st),
                    Err(_) => std::thread::sleep(core::time::Duration::from_millis(5)),
                }
            }
        });
        Ok(Self {
            addr,
            model,
            stop,
            thread: Some(thread),
        })
    }

    /// `HOST:PORT` to connect to (`--gripper tcp:HOST:PORT`).
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// A copy of the gripper's registers now.
    pub fn model(&self) -> RegisterModel {
        self.model.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

fn serve(mut s: TcpStream, model: &Mutex<RegisterModel>, stop: &AtomicBool) {
    let _ = s.set_nonblocking(false);
    let _ = s.set_read_timeout(Some(core::time::Duration::from_millis(200)));
    loop {
        let Some(req) = read_request(&mut s) else {
            // A read timeout: go on unless asked to stop; EOF ends the connection.
            let mut probe = [0u8; 1];
            match s.peek(&mut probe) {
                Ok(0) => return,
                _ if stop.load(Ordering::SeqCst) => return,
                _ => continue,
            }
        };
        let answer = model
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .respond(&req);
        if let Some(a) = answer {
            if s.write_all(&a).is_err() {
                return;
            }
        }
    }
}

impl Drop for RobotiqPeer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
