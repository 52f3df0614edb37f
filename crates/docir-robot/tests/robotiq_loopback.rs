//! The Robotiq driver end to end against a Modbus RTU responder on 127.0.0.1: the crate's
//! simulated 2F gripper (`robotiq_peer`) that activates, moves, detects an object, and here
//! misbehaves on demand.
#![cfg(feature = "robotiq")]

use core::time::Duration;
use std::io::Write;
use std::net::{TcpListener, TcpStream};
use std::thread::JoinHandle;
use std::time::Instant;

use docir_robot::modbus::{self, ObjectStatus};
use docir_robot::robotiq::{Robotiq2F, RobotiqConfig, RobotiqError};
use docir_robot::robotiq_peer::{read_request, RegisterModel};
use docir_robot::{Error, ErrorKind, Gripper, GripperCommand};

/// What the responder does with the `n`-th request (0-based) it receives.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fault {
    None,
    BadCrc,
    WrongSlave,
    Exception(u8),
    /// Answer only the first 4 bytes, then stay silent.
    Short,
    /// Do not answer.
    Silent,
    /// Close the connection instead of answering.
    Drop,
    /// Report gripper fault code `gFLT` from now on.
    Gflt(u8),
}

/// Serves one connection; `faults(n)` picks the behaviour for request `n`. The thread ends
/// when the client disconnects, on `Drop`, or after 5 s of silence.
fn serve(object_at: Option<u8>, faults: fn(usize) -> Fault) -> (String, JoinHandle<usize>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let h = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut sim = RegisterModel::new(object_at);
        let mut n = 0;
        while let Some(req) = read_request(&mut s) {
            let fault = faults(n);
            n += 1;
            assert_eq!(
                modbus::crc16(&req[..req.len() - 2]).to_le_bytes(),
                [req[req.len() - 2], req[req.len() - 1]],
                "driver sent a bad CRC"
            );
            let fc = req[1];
            let expect = if fc == 0x10 {
                modbus::robotiq_write_expect(req[0])
            } else {
                modbus::robotiq_status_expect(req[0])
            };
            let mut out = [0u8; 64];
            let mut len = if fc == 0x10 {
                sim.write(&req[7..13]);
                modbus::encode_response(&expect, &[], &mut out).unwrap()
            } else {
                if let Fault::Gflt(code) = fault {
                    sim.fault = code;
                }
                let data = sim.status().to_bytes();
                modbus::encode_response(&expect, &data, &mut out).unwrap()
            };
            match fault {
                Fault::None | Fault::Gflt(_) => {}
                Fault::BadCrc => out[len - 1] ^= 0xFF,
                Fault::WrongSlave => {
                    out[0] = 7;
                    let c = modbus::crc16(&out[..len - 2]).to_le_bytes();
                    out[len - 2..len].copy_from_slice(&c);
                }
                Fault::Exception(code) => {
                    let ex = modbus::encode_exception(req[0], fc, code);
                    out[..5].copy_from_slice(&ex);
                    len = 5;
                }
                Fault::Short => len = 4,
                Fault::Silent => continue,
                Fault::Drop => return n,
            }
            if s.write_all(&out[..len]).is_err() {
                return n;
            }
        }
        n
    });
    (addr, h)
}

fn cfg() -> RobotiqConfig {
    RobotiqConfig {
        timeout: Duration::from_millis(150),
        activation_timeout: Duration::from_secs(2),
        poll_interval: Duration::from_millis(1),
        ..Default::default()
    }
}

#[test]
fn activate_move_grasp_status() {
    let (addr, h) = serve(Some(150), |_| Fault::None);
    let mut g = Robotiq2F::connect_tcp(&addr, cfg()).unwrap();
    let s = g.activate_blocking().unwrap();
    assert!(s.is_ready());
    g.close().unwrap();
    let st = g.state().unwrap();
    assert!(st.moving && !st.grasped, "{st:?}");
    let s = g.wait_motion(Duration::from_secs(2)).unwrap();
    assert_eq!(s.position, 150);
    let st = g.state().unwrap();
    assert!(st.grasped && !st.moving && st.ready, "{st:?}");
    assert!((st.opening_m - 0.140 * (1.0 - 150.0 / 255.0)).abs() < 1e-6);
    g.open().unwrap();
    let s = g.wait_motion(Duration::from_secs(2)).unwrap();
    assert_eq!(s.position, 0);
    assert!(!g.state().unwrap().grasped);
    drop(g);
    assert!(h.join().unwrap() > 8);
}

#[test]
fn an_active_gripper_is_not_reset_by_activate() {
    let (addr, h) = serve(Some(150), |_| Fault::None);
    let stream = TcpStream::connect(&addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_millis(150)))
        .unwrap();
    let mut g = Robotiq2F::new(stream.try_clone().unwrap(), cfg());
    g.activate().unwrap();
    g.close().unwrap();
    g.wait_motion(Duration::from_secs(2)).unwrap();
    assert!(g.state().unwrap().grasped);
    // A second program start (a new driver on the same, still active gripper): activate()
    // reads the status and leaves the grasp alone.
    drop(g);
    let mut again = Robotiq2F::new(stream, cfg());
    again.activate().unwrap();
    let st = again.state().unwrap();
    assert!(
        st.grasped && st.ready,
        "the held object was dropped: {st:?}"
    );
    drop(again);
    h.join().unwrap();
}

#[test]
fn move_to_explicit_position() {
    let (addr, h) = serve(None, |_| Fault::None);
    let mut g = Robotiq2F::connect_tcp(&addr, cfg()).unwrap();
    g.activate().unwrap();
    g.command(&GripperCommand {
        position: 0.5,
        speed: 0.2,
        force: 0.1,
    })
    .unwrap();
    let r = *g.last_request();
    assert_eq!((r.position, r.speed, r.force), (128, 51, 26));
    let s = g.wait_motion(Duration::from_secs(2)).unwrap();
    assert_eq!((s.position, s.object), (128, ObjectStatus::AtTarget));
    drop(g);
    h.join().unwrap();
}

fn expect_err(faults: fn(usize) -> Fault, n_ok: usize) -> RobotiqError {
    let (addr, h) = serve(None, faults);
    let mut g = Robotiq2F::connect_tcp(&addr, cfg()).unwrap();
    for _ in 0..n_ok {
        g.status().unwrap();
    }
    let t = Instant::now();
    let e = g.status().unwrap_err();
    assert!(
        t.elapsed() < Duration::from_secs(1),
        "error took {:?}",
        t.elapsed()
    );
    drop(g);
    h.join().unwrap();
    e
}

#[test]
fn bad_crc_is_a_protocol_error() {
    let e = expect_err(|n| if n == 1 { Fault::BadCrc } else { Fault::None }, 1);
    assert!(matches!(e, RobotiqError::Frame { .. }), "{e}");
    assert_eq!(e.kind(), ErrorKind::Protocol);
    assert!(e.to_string().contains("CRC"), "{e}");
}

#[test]
fn wrong_slave_is_a_protocol_error() {
    let e = expect_err(|_| Fault::WrongSlave, 0);
    assert!(e.to_string().contains("slave 7"), "{e}");
}

#[test]
fn exception_codes_are_reported() {
    let e = expect_err(|_| Fault::Exception(2), 0);
    assert!(
        matches!(
            e,
            RobotiqError::Frame {
                source: modbus::FrameError::Exception { code: 2, .. },
                ..
            }
        ),
        "{e}"
    );
    let e = expect_err(|_| Fault::Exception(6), 0);
    assert!(e.to_string().contains("busy"), "{e}");
}

#[test]
fn short_read_times_out_bounded() {
    let e = expect_err(|_| Fault::Short, 0);
    assert!(
        matches!(e, RobotiqError::Timeout { received: 4, .. }),
        "{e}"
    );
    assert_eq!(e.kind(), ErrorKind::Timeout);
}

#[test]
fn silence_times_out_and_driver_recovers() {
    let (addr, h) = serve(None, |n| if n == 0 { Fault::Silent } else { Fault::None });
    let mut g = Robotiq2F::connect_tcp(&addr, cfg()).unwrap();
    let t = Instant::now();
    let e = g.status().unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    assert!(t.elapsed() < Duration::from_millis(500));
    // The next exchange works again.
    assert!(!g.status().unwrap().is_ready());
    drop(g);
    h.join().unwrap();
}

#[test]
fn gripper_fault_becomes_an_error() {
    let (addr, h) = serve(None, |n| {
        if n >= 6 {
            Fault::Gflt(0x0E)
        } else {
            Fault::None
        }
    });
    let mut g = Robotiq2F::connect_tcp(&addr, cfg()).unwrap();
    g.activate().unwrap();
    g.close().unwrap();
    let e = loop {
        match g.state() {
            Ok(_) => continue,
            Err(e) => break e,
        }
    };
    assert!(matches!(e, RobotiqError::Fault { code: 0x0E, .. }), "{e}");
    assert_eq!(e.kind(), ErrorKind::DeviceFault);
    drop(g);
    h.join().unwrap();
}

#[test]
fn dropped_connection_mid_motion_is_surfaced_fast() {
    // Requests: status (not active yet), reset, activate, 3 polls, close, then the link dies
    // on the next poll.
    let (addr, h) = serve(None, |n| if n == 8 { Fault::Drop } else { Fault::None });
    let mut g = Robotiq2F::connect_tcp(&addr, cfg()).unwrap();
    g.activate().unwrap();
    g.close().unwrap();
    g.state().unwrap();
    let t = Instant::now();
    let e = g.wait_motion(Duration::from_secs(2)).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "{:?}",
        t.elapsed()
    );
    // Every further call fails fast too; nothing hangs.
    let t = Instant::now();
    assert!(g.state().is_err());
    assert!(g.close().is_err());
    assert!(t.elapsed() < Duration::from_millis(500));
    h.join().unwrap();
}

#[test]
fn unreachable_port_is_an_open_error() {
    // Bind then drop a listener: nobody listens on that port any more.
    let addr = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().to_string()
    };
    let e = Robotiq2F::connect_tcp(&addr, cfg()).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
}

#[test]
fn the_peer_keeps_its_state_across_connections() {
    use docir_robot::robotiq_peer::RobotiqPeer;
    let peer = RobotiqPeer::spawn(RegisterModel::new(Some(120))).unwrap();
    let mut g = Robotiq2F::connect_tcp(peer.addr(), cfg()).unwrap();
    g.activate().unwrap();
    g.close().unwrap();
    g.wait_motion(Duration::from_secs(2)).unwrap();
    drop(g);
    // The next program finds it active and holding: activate() does not reset it.
    let mut g = Robotiq2F::connect_tcp(peer.addr(), cfg()).unwrap();
    g.activate().unwrap();
    let st = g.state().unwrap();
    assert!(st.grasped && st.ready, "{st:?}");
    assert_eq!(peer.model().activations, 1);
    assert_eq!(peer.model().position, 120);
}
