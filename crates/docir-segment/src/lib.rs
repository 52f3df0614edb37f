#![doc = include_str!("../README.md")]
#![warn(missing_docs, missing_debug_implementations)]

mod amx;
mod classes;
mod config;
mod convert;
mod dataset;
mod error;
mod fused;
mod head;
mod interp;
mod metrics;
mod model;
mod panels;
mod scratch;
mod shards;
#[cfg(feature = "sim")]
pub mod sim_export;
mod train;
pub mod vit;
mod viz;
pub mod weights;

pub use classes::{ClassInfo, ClassKind, ClassList};
pub use config::{
    DecoderConfig, SegmenterConfig, VitConfig, HUGGING_FACE_INTERPOLATE_OFFSET, IMAGENET_MEAN,
    IMAGENET_STD, ORIGINAL_INTERPOLATE_OFFSET,
};
pub use convert::{convert_masks, ConvertReport};
pub use dataset::{
    create_dataset_dir, find_class_file, read_label, read_rgb, write_frame, write_label, write_rgb,
    Dataset, LabelledFrame, CLASS_FILES, IMAGES_DIR, LABELS_DIR,
};
pub use error::{Result, SegmentError};
pub use metrics::{Confusion, EvalReport};
pub use model::{Segmentation, Segmenter, CONFIG_FILE, WEIGHTS_FILE};
pub use shards::Shards;
pub use train::{
    evaluate, finetune, trainable_names, Augment, TrainConfig, TrainOutcome, Trainable,
};
pub use vit::{flatten_block_params, TensorMap, Vit};
pub use viz::overlay;
pub use weights::{load_backbone, read_backbone, BackboneFile, NamingScheme, TensorProblem};

#[cfg(test)]
mod tests;
