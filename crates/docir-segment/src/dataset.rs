//! The on-disk dataset: `images/<name>.png` (RGB), `labels/<name>.png` (8- or 16-bit
//! greyscale, one label value per pixel) and a class list (`classes.toml`, `classes.json` or
//! `classes.txt`). Every image needs its label and vice versa, all frames share one size, and
//! every label value must be in the class list: anything else is an error naming the file.

use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageBuffer, Luma, Rgb};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::classes::{ClassList, NO_CLASS};
use crate::error::{Result, SegmentError};

/// Folder of RGB frames inside a dataset.
pub const IMAGES_DIR: &str = "images";
/// Folder of label images inside a dataset.
pub const LABELS_DIR: &str = "labels";
/// Class list file names tried, in order.
pub const CLASS_FILES: [&str; 3] = ["classes.toml", "classes.json", "classes.txt"];

/// One labelled frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelledFrame {
    /// File stem shared by the image and its label.
    pub name: String,
    /// RGB u8, HWC row-major.
    pub rgb: Vec<u8>,
    /// Class index per pixel (already mapped from label values).
    pub classes: Vec<u16>,
}

/// A loaded dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The folder it was read from.
    pub root: PathBuf,
    /// The class list.
    pub classes: ClassList,
    /// Frame width.
    pub width: usize,
    /// Frame height.
    pub height: usize,
    /// Frames sorted by name.
    pub frames: Vec<LabelledFrame>,
}

/// Finds the class list file of a dataset folder.
///
/// # Errors
/// [`SegmentError::Io`] when none of [`CLASS_FILES`] exists.
pub fn find_class_file(dir: &Path) -> Result<PathBuf> {
    CLASS_FILES
        .iter()
        .map(|f| dir.join(f))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            SegmentError::io(
                dir,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no class list (classes.toml, classes.json or classes.txt)",
                ),
            )
        })
}

fn png_stems(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let rd = std::fs::read_dir(dir).map_err(|e| SegmentError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| SegmentError::io(dir, e))?;
        let p = entry.path();
        if !p.is_file() {
            continue;
        }
        let is_png = p
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("png"));
        if !is_png {
            return Err(SegmentError::parse(
                &p,
                "not a PNG file (datasets hold only PNG images and labels)",
            ));
        }
        let stem = p
            .file_stem()
            .and_then(|s| s.to_str())
            .ok_or_else(|| SegmentError::parse(&p, "file name is not valid UTF-8"))?
            .to_string();
        out.push((stem, p));
    }
    out.sort();
    Ok(out)
}

/// Reads an RGB image (grey and RGBA are converted; alpha is dropped).
///
/// # Errors
/// [`SegmentError::Image`] naming the file.
pub fn read_rgb(path: &Path) -> Result<(Vec<u8>, usize, usize)> {
    let img = image::open(path).map_err(|e| SegmentError::image(path, e))?;
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    Ok((rgb.into_raw(), w as usize, h as usize))
}

/// Reads a label image (8- or 16-bit greyscale) as raw label values.
///
/// # Errors
/// [`SegmentError::Image`] if unreadable, [`SegmentError::LabelFormat`] for colour images.
pub fn read_label(path: &Path) -> Result<(Vec<u16>, usize, usize)> {
    let img = image::open(path).map_err(|e| SegmentError::image(path, e))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let v = match img {
        DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(u16::from).collect(),
        DynamicImage::ImageLuma16(b) => b.into_raw(),
        other => {
            return Err(SegmentError::LabelFormat {
                path: path.to_path_buf(),
                colour: format!("{:?}", other.color()),
            })
        }
    };
    Ok((v, w, h))
}

/// Writes an RGB u8 HWC image as PNG.
///
/// # Errors
/// [`SegmentError::Image`] naming the file; [`SegmentError::BufferSize`].
pub fn write_rgb(path: &Path, rgb: &[u8], width: usize, height: usize) -> Result<()> {
    crate::model::check_rgb(rgb, width, height)?;
    let buf: ImageBuffer<Rgb<u8>, Vec<u8>> =
        ImageBuffer::from_raw(width as u32, height as u32, rgb.to_vec()).ok_or(
            SegmentError::BufferSize {
                got: rgb.len(),
                expected: width * height * 3,
                width,
                height,
                channels: 3,
            },
        )?;
    buf.save(path).map_err(|e| SegmentError::image(path, e))
}

/// Writes a label image: 8-bit when every value fits, 16-bit otherwise.
///
/// # Errors
/// [`SegmentError::Image`] naming the file; [`SegmentError::BufferSize`].
pub fn write_label(path: &Path, labels: &[u16], width: usize, height: usize) -> Result<()> {
    let size_err = SegmentError::BufferSize {
        got: labels.len(),
        expected: width * height,
        width,
        height,
        channels: 1,
    };
    if labels.len() != width * height {
        return Err(size_err);
    }
    let res = if labels.iter().all(|&v| v < 256) {
        let raw: Vec<u8> = labels.iter().map(|&v| v as u8).collect();
        ImageBuffer::<Luma<u8>, Vec<u8>>::from_raw(width as u32, height as u32, raw)
            .ok_or(size_err)?
            .save(path)
    } else {
        ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(width as u32, height as u32, labels.to_vec())
            .ok_or(size_err)?
            .save(path)
    };
    res.map_err(|e| SegmentError::image(path, e))
}

/// Creates the dataset folders and writes the class list as `classes.toml`.
///
/// # Errors
/// [`SegmentError::Io`] naming the folder.
pub fn create_dataset_dir(dir: &Path, classes: &ClassList) -> Result<()> {
    for sub in [IMAGES_DIR, LABELS_DIR] {
        let d = dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| SegmentError::io(&d, e))?;
    }
    classes.save_toml(dir.join(CLASS_FILES[0]))
}

/// Writes one frame (label values = class label values of `classes`).
///
/// # Errors
/// As [`write_rgb`] and [`write_label`].
pub fn write_frame(
    dir: &Path,
    name: &str,
    rgb: &[u8],
    class_ids: &[u16],
    width: usize,
    height: usize,
    classes: &ClassList,
) -> Result<()> {
    let labels: Vec<u16> = class_ids
        .iter()
        .map(|&c| classes.label_of(usize::from(c)))
        .collect();
    write_rgb(
        &dir.join(IMAGES_DIR).join(format!("{name}.png")),
        rgb,
        width,
        height,
    )?;
    write_label(
        &dir.join(LABELS_DIR).join(format!("{name}.png")),
        &labels,
        width,
        height,
    )
}

impl Dataset {
    /// Loads a dataset folder with its own class list.
    ///
    /// # Errors
    /// Every inconsistency is an error naming the file: unreadable images, missing partners,
    /// mismatched or inconsistent sizes, label values outside the class list, no frames.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let classes = ClassList::load(find_class_file(dir)?)?;
        Self::load_with_classes(dir, classes)
    }

    /// Loads a dataset folder, reading labels against `classes` (e.g. a checkpoint's).
    ///
    /// # Errors
    /// As [`Dataset::load`].
    pub fn load_with_classes(dir: impl AsRef<Path>, classes: ClassList) -> Result<Self> {
        let dir = dir.as_ref();
        classes.validate()?;
        let images = png_stems(&dir.join(IMAGES_DIR))?;
        let labels = png_stems(&dir.join(LABELS_DIR))?;
        for (stem, p) in &labels {
            if !images.iter().any(|(s, _)| s == stem) {
                return Err(SegmentError::MissingPair {
                    path: p.clone(),
                    missing: format!(
                        "image {}",
                        dir.join(IMAGES_DIR).join(format!("{stem}.png")).display()
                    ),
                });
            }
        }
        let lut = classes.label_lut();
        let mut frames = Vec::with_capacity(images.len());
        let mut size: Option<(usize, usize, PathBuf)> = None;
        for (stem, ipath) in images {
            let lpath = dir.join(LABELS_DIR).join(format!("{stem}.png"));
            if !lpath.is_file() {
                return Err(SegmentError::MissingPair {
                    path: ipath,
                    missing: format!("label {}", lpath.display()),
                });
            }
            let (rgb, w, h) = read_rgb(&ipath)?;
            let (lab, lw, lh) = read_label(&lpath)?;
            if (lw, lh) != (w, h) {
                return Err(wrong_size(&lpath, lw, lh, w, h));
            }
            match &size {
                None => size = Some((w, h, ipath.clone())),
                Some((sw, sh, _)) if (*sw, *sh) != (w, h) => {
                    return Err(wrong_size(&ipath, w, h, *sw, *sh));
                }
                Some(_) => {}
            }
            let mut cls = Vec::with_capacity(lab.len());
            for (i, &v) in lab.iter().enumerate() {
                let c = lut[usize::from(v)];
                if c == NO_CLASS {
                    return Err(SegmentError::UnknownLabel {
                        path: lpath,
                        value: v,
                        x: (i % w) as u32,
                        y: (i / w) as u32,
                        classes: classes.len(),
                    });
                }
                cls.push(c);
            }
            frames.push(LabelledFrame {
                name: stem,
                rgb,
                classes: cls,
            });
        }
        let Some((width, height, _)) = size else {
            return Err(SegmentError::EmptyDataset {
                path: dir.to_path_buf(),
            });
        };
        Ok(Self {
            root: dir.to_path_buf(),
            classes,
            width,
            height,
            frames,
        })
    }

    /// Several datasets as one, their frames in the order given: e.g. the base and the wrist
    /// camera's frames for one segmenter of both views (the paper fine-tunes one ViT-S on both).
    /// [`Dataset::root`] is the first part's.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] for no parts, or a part whose class list differs from the
    /// first's (both folders named); [`SegmentError::WrongSize`] for a part whose frames have
    /// another size than the first's (its first image named).
    pub fn merge(parts: Vec<Dataset>) -> Result<Self> {
        let mut parts = parts.into_iter();
        let Some(mut all) = parts.next() else {
            return Err(SegmentError::InvalidConfig("no dataset to merge".into()));
        };
        for p in parts {
            if p.classes != all.classes {
                return Err(SegmentError::InvalidConfig(format!(
                    "datasets {} and {} have different class lists",
                    all.root.display(),
                    p.root.display()
                )));
            }
            p.check_size(all.width, all.height)?;
            all.frames.extend(p.frames);
        }
        Ok(all)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are no frames (never true for a loaded dataset).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// A seeded train / held-out split of frame indices; at least one frame on each side when
    /// there are two or more frames.
    pub fn split(&self, held_out: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let mut idx: Vec<usize> = (0..self.frames.len()).collect();
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let n = idx.len();
        let mut k = (n as f64 * held_out.clamp(0.0, 1.0)).round() as usize;
        if n >= 2 {
            k = k.clamp(1, n - 1);
        }
        let val = idx.split_off(n - k);
        (idx, val)
    }

    /// Pixels of each class over the given frames.
    pub fn class_pixel_counts(&self, frames: &[usize]) -> Vec<u64> {
        let mut c = vec![0u64; self.classes.len()];
        for &f in frames {
            for &v in &self.frames[f].classes {
                c[usize::from(v)] += 1;
            }
        }
        c
    }

    /// Checks the frames have the size a model runs at.
    ///
    /// # Errors
    /// [`SegmentError::WrongSize`] naming the first image.
    pub fn check_size(&self, width: usize, height: usize) -> Result<()> {
        if (self.width, self.height) != (width, height) {
            let p = self
                .root
                .join(IMAGES_DIR)
                .join(format!("{}.png", self.frames[0].name));
            return Err(wrong_size(&p, self.width, self.height, width, height));
        }
        Ok(())
    }
}

fn wrong_size(path: &Path, w: usize, h: usize, want_w: usize, want_h: usize) -> SegmentError {
    SegmentError::WrongSize {
        path: path.to_path_buf(),
        got_w: w as u32,
        got_h: h as u32,
        want_w: want_w as u32,
        want_h: want_h as u32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tests::{tiny_classes, tmp_dir};

    fn write_small(dir: &Path, n: usize) {
        let classes = tiny_classes();
        create_dataset_dir(dir, &classes).unwrap();
        for i in 0..n {
            let rgb: Vec<u8> = (0..8 * 6 * 3).map(|k| ((k + i) * 7 % 256) as u8).collect();
            let ids: Vec<u16> = (0..48).map(|k| ((k + i) % 3) as u16).collect();
            write_frame(dir, &format!("f{i:03}"), &rgb, &ids, 8, 6, &classes).unwrap();
        }
    }

    #[test]
    fn round_trip_and_split() {
        let d = tmp_dir("ds-ok");
        write_small(&d, 5);
        let ds = Dataset::load(&d).unwrap();
        assert_eq!((ds.len(), ds.width, ds.height), (5, 8, 6));
        assert_eq!(ds.frames[1].classes[0], 1);
        assert_eq!(ds.frames[2].rgb[0], 14);
        let (a, b) = ds.split(0.2, 1);
        assert_eq!((a.len(), b.len()), (4, 1));
        assert_eq!(ds.split(0.2, 1), (a.clone(), b.clone()));
        assert_eq!(
            ds.class_pixel_counts(&[0, 1, 2, 3, 4]).iter().sum::<u64>(),
            240
        );
        assert!(ds.check_size(8, 6).is_ok());
        let e = ds.check_size(16, 16).unwrap_err().to_string();
        assert!(
            e.contains("f000.png") && e.contains("8x6") && e.contains("16x16"),
            "{e}"
        );
    }

    #[test]
    fn datasets_merge_in_order_and_refuse_other_classes_or_sizes() {
        let (a, b) = (tmp_dir("ds-merge-a"), tmp_dir("ds-merge-b"));
        write_small(&a, 2);
        write_small(&b, 3);
        let (da, db) = (Dataset::load(&a).unwrap(), Dataset::load(&b).unwrap());
        let m = Dataset::merge(vec![da.clone(), db.clone()]).unwrap();
        assert_eq!((m.len(), m.width, m.height, &m.root), (5, 8, 6, &a));
        assert_eq!(m.frames[..2], da.frames[..]);
        assert_eq!(m.frames[2..], db.frames[..]);
        assert!(Dataset::merge(Vec::new()).is_err());
        let mut other = db.clone();
        other.classes.class.swap(1, 2);
        let e = Dataset::merge(vec![da.clone(), other])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("different class lists") && e.contains("ds-merge-b"),
            "{e}"
        );
        let mut bigger = db;
        bigger.width = 16;
        let e = Dataset::merge(vec![da, bigger]).unwrap_err().to_string();
        assert!(
            e.contains("f000.png") && e.contains("16x6") && e.contains("8x6"),
            "{e}"
        );
    }

    #[test]
    fn missing_partners_are_named() {
        let d = tmp_dir("ds-pair");
        write_small(&d, 2);
        std::fs::remove_file(d.join(LABELS_DIR).join("f001.png")).unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(
            e.contains("f001.png") && e.contains("no matching label"),
            "{e}"
        );
        let d = tmp_dir("ds-pair2");
        write_small(&d, 2);
        std::fs::remove_file(d.join(IMAGES_DIR).join("f000.png")).unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(
            e.contains("labels/f000.png") && e.contains("no matching image"),
            "{e}"
        );
    }

    #[test]
    fn unknown_labels_wrong_sizes_and_bad_files_are_named() {
        let d = tmp_dir("ds-bad");
        write_small(&d, 2);
        let mut lab = vec![0u16; 48];
        lab[8 + 3] = 9;
        write_label(&d.join(LABELS_DIR).join("f001.png"), &lab, 8, 6).unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(
            e.contains("f001.png") && e.contains("label 9") && e.contains("(3, 1)"),
            "{e}"
        );

        write_label(&d.join(LABELS_DIR).join("f001.png"), &[0u16; 35], 7, 5).unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(e.contains("labels/f001.png") && e.contains("7x5"), "{e}");

        let d = tmp_dir("ds-bad2");
        write_small(&d, 2);
        write_rgb(&d.join(IMAGES_DIR).join("f001.png"), &[0u8; 3 * 16], 4, 4).unwrap();
        write_label(&d.join(LABELS_DIR).join("f001.png"), &[0u16; 16], 4, 4).unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(
            e.contains("images/f001.png") && e.contains("4x4") && e.contains("8x6"),
            "{e}"
        );

        std::fs::write(d.join(IMAGES_DIR).join("f001.png"), b"not a png").unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(e.contains("images/f001.png"), "{e}");

        let d = tmp_dir("ds-bad3");
        write_small(&d, 1);
        write_rgb(&d.join(LABELS_DIR).join("f000.png"), &[0u8; 3 * 48], 8, 6).unwrap();
        let e = Dataset::load(&d).unwrap_err().to_string();
        assert!(e.contains("greyscale") && e.contains("f000.png"), "{e}");

        let d = tmp_dir("ds-empty");
        create_dataset_dir(&d, &tiny_classes()).unwrap();
        assert!(matches!(
            Dataset::load(&d),
            Err(SegmentError::EmptyDataset { .. })
        ));
    }

    #[test]
    fn sixteen_bit_labels_map_through_the_class_list() {
        let d = tmp_dir("ds-16");
        let mut classes = tiny_classes();
        classes.class[2].label = Some(1000);
        create_dataset_dir(&d, &classes).unwrap();
        let ids: Vec<u16> = (0..48).map(|k| (k % 3) as u16).collect();
        write_frame(&d, "a", &[9u8; 144], &ids, 8, 6, &classes).unwrap();
        let ds = Dataset::load(&d).unwrap();
        assert_eq!(ds.frames[0].classes, ids);
    }
}
