//! KITTI-style calibration text files: `KEY: v1 v2 ...` per line.

use super::SourceError;
use crate::geometry::Se3;
use nalgebra::{Matrix3, Vector3};
use std::path::{Path, PathBuf};

/// A parsed `KEY: values` file. Values are parsed when asked for, so that non-numeric
/// lines (`calib_time: ...`) do not fail the file.
#[derive(Debug, Clone)]
pub struct CalibFile {
    path: PathBuf,
    entries: Vec<(usize, String, String)>,
}

impl CalibFile {
    pub fn read(path: &Path) -> Result<Self, SourceError> {
        let text = std::fs::read_to_string(path).map_err(|e| SourceError::io(path, &e))?;
        Ok(Self::parse(path, &text))
    }

    pub fn parse(path: &Path, text: &str) -> Self {
        let entries = text
            .lines()
            .enumerate()
            .filter_map(|(i, line)| {
                let (k, v) = line.split_once(':')?;
                Some((i + 1, k.trim().to_string(), v.trim().to_string()))
            })
            .collect();
        Self { path: path.to_path_buf(), entries }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn has(&self, key: &str) -> bool {
        self.entries.iter().any(|(_, k, _)| k == key)
    }

    /// The values of `key`, which must be exactly `n` finite numbers.
    pub fn numbers(&self, key: &str, n: usize) -> Result<Vec<f64>, SourceError> {
        let Some((line, _, raw)) = self.entries.iter().find(|(_, k, _)| k == key) else {
            return Err(SourceError::MissingKey { path: self.path.clone(), key: key.to_string() });
        };
        let err = |detail: String| SourceError::CalibLine {
            path: self.path.clone(),
            line: *line,
            key: key.to_string(),
            detail,
        };
        let mut out = Vec::with_capacity(n);
        for tok in raw.split_whitespace() {
            let v: f64 = tok.parse().map_err(|_| err(format!("{tok:?} is not a number")))?;
            if !v.is_finite() {
                return Err(err(format!("{tok:?} is not finite")));
            }
            out.push(v);
        }
        if out.len() != n {
            return Err(err(format!("{} numbers, expected {n}", out.len())));
        }
        Ok(out)
    }

    /// A 3x4 row-major matrix (`P2`, `Tr_velo_to_cam`, ...).
    pub fn mat3x4(&self, key: &str) -> Result<[f64; 12], SourceError> {
        let v = self.numbers(key, 12)?;
        Ok(std::array::from_fn(|i| v[i]))
    }

    /// A 3x3 row-major matrix.
    pub fn mat3(&self, key: &str) -> Result<Matrix3<f64>, SourceError> {
        let v = self.numbers(key, 9)?;
        Ok(Matrix3::from_row_slice(&v))
    }

    /// A rigid transform from a 3x4 entry.
    pub fn se3_3x4(&self, key: &str) -> Result<Se3, SourceError> {
        let m = self.mat3x4(key)?;
        Se3::from_3x4_row_major(&m).map_err(|source| SourceError::Extrinsic {
            path: self.path.clone(),
            what: key.to_string(),
            source,
        })
    }

    /// A rigid transform from separate `R` (9 numbers) and `T` (3 numbers) entries.
    pub fn se3_r_t(&self, r_key: &str, t_key: &str) -> Result<Se3, SourceError> {
        let r = self.mat3(r_key)?;
        let t = self.numbers(t_key, 3)?;
        Se3::from_rt(&r, &Vector3::new(t[0], t[1], t[2])).map_err(|source| SourceError::Extrinsic {
            path: self.path.clone(),
            what: format!("{r_key}/{t_key}"),
            source,
        })
    }

    /// A rectifying rotation (`R_rect_00`, `R0_rect`) as a transform.
    pub fn rotation(&self, key: &str) -> Result<Se3, SourceError> {
        let r = self.mat3(key)?;
        Se3::from_rt(&r, &Vector3::zeros()).map_err(|source| SourceError::Extrinsic {
            path: self.path.clone(),
            what: key.to_string(),
            source,
        })
    }
}

/// The two conventions for the offset of a rectified camera from rectified camera 0.
/// `full`: `t = K^-1 P[:, 3]` (all three components); `fx-only`: `t = (P[0,3] / fx, 0, 0)`,
/// as many papers use. They differ by 3-4 mm on KITTI's camera 2.
pub fn rect_offsets(p: &[f64; 12]) -> (Vector3<f64>, Vector3<f64>) {
    let k = Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
    let col = Vector3::new(p[3], p[7], p[11]);
    let full = k.try_inverse().map_or(Vector3::zeros(), |ki| ki * col);
    let fx_only = Vector3::new(p[3] / p[0], 0.0, 0.0);
    (full, fx_only)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Catches a calib line that silently loses a number.
    #[test]
    fn eleven_numbers_name_line_and_key() {
        let text = "calib_time: 09-Jan-2012\nP2: 1 2 3 4 5 6 7 8 9 10 11\n";
        let c = CalibFile::parse(Path::new("calib.txt"), text);
        let e = c.mat3x4("P2").unwrap_err().to_string();
        assert!(
            e.contains("calib.txt")
                && e.contains("line 2")
                && e.contains("P2")
                && e.contains("11 numbers, expected 12"),
            "{e}"
        );
        let e = c.mat3x4("P3").unwrap_err().to_string();
        assert!(e.contains("no \"P3\" entry"), "{e}");
        let c = CalibFile::parse(Path::new("c.txt"), "T: 1 x 3\n");
        assert!(c.numbers("T", 3).unwrap_err().to_string().contains("\"x\" is not a number"));
    }

    #[test]
    fn kitti_cam2_offsets_match_the_documented_values() {
        let p = [
            7.215377e+02,
            0.0,
            6.095593e+02,
            4.485728e+01,
            0.0,
            7.215377e+02,
            1.728540e+02,
            2.163791e-01,
            0.0,
            0.0,
            1.0,
            2.745884e-03,
        ];
        let (full, fx) = rect_offsets(&p);
        assert!((full - Vector3::new(0.05985, -0.00036, 0.00275)).abs().max() < 2e-5, "{full}");
        assert!((fx.x - 0.06217).abs() < 1e-4 && fx.y == 0.0);
    }
}
