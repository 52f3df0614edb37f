#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

extern crate alloc;

// The fast CPU paths: the convolutions, the encoders built on them, the fused optimiser.
pub mod conv;
pub mod encoder;
pub mod optim;

pub mod actor_critic;
mod allocator;
pub mod checkpoint;
pub mod device;
pub mod error;
pub mod eval;
pub mod limits;
pub mod metrics;
pub mod obs;
pub mod peak;
pub mod plot;
pub mod ppo;
pub mod toy;
pub mod train;
pub mod venv;

pub use actor_critic::{ActionAndValue, ActorCritic, PolicyConfig};
pub use allocator::{candle_ops_inline, one_malloc_arena, tune_allocator};
pub use device::device;
pub use error::{OutputComponent, PolicyError, Result};
pub use obs::{CameraView, Method, ObsBatch, ObsEncoder, ObsSpec, ObsTensors};
