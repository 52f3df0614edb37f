//! Upper bounds on the sizes a config may ask for.
//!
//! A checkpoint's `config.json` is user input: a damaged or hostile one must fail with a
//! [`PolicyError::Config`] naming the field, not abort the process when the network is
//! allocated. [`crate::ObsSpec::validate`] and [`crate::PolicyConfig::validate`] check these
//! bounds first, before anything sized by the config is allocated, and the total parameter
//! count with checked arithmetic.

use crate::{PolicyError, Result};

/// Largest image width or height (pixels), as the simulator's own limit.
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Most camera views a network may read.
pub const MAX_VIEWS: usize = 8;
/// Largest layer width: MLP hidden sizes, projections, embeddings, encoder features, and the
/// length of the proprioception and state vectors and of the target-id table.
pub const MAX_WIDTH: usize = 65_536;
/// Most input channels of an image encoder.
pub const MAX_CHANNELS: usize = 1024;
/// Most hidden layers of the MLP trunk.
pub const MAX_LAYERS: usize = 64;
/// Most scalar parameters a network may have (4 GB of f32).
pub const MAX_PARAMETERS: usize = 1_000_000_000;

/// `Ok` when `value <= max`, else a [`PolicyError::Config`] naming `field` and `value`.
pub(crate) fn at_most(field: &str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(PolicyError::Config(alloc::format!(
            "{field} = {value} is out of range (at most {max})"
        )));
    }
    Ok(())
}
