//! Reading an extrinsic from a file the user gives, and the extrinsic specs every command
//! takes (`--init`, `overlay --extrinsic/--compare`, a deploy file's `init`): `file:PATH` or a
//! bare path, `reference`, `reference+perturb:DEG,M`, ...
//!
//! Accepted: JSON with `camera_from_lidar` as a 4x4 row-major array, or as an object with a
//! `matrix` 4x4 array (our result files); or plain text with 12 (3x4) or 16 (4x4) numbers,
//! row-major, whitespace or comma separated, `#` starting a comment to the end of its line.
//! Every form means `camera_from_lidar`.

use crate::geometry::{sample_perturbation, PerturbRange, Se3};
use anyhow::Context;
use nalgebra::{Matrix3, Matrix4, Vector3};
use rand::SeedableRng;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum ExtrinsicFileError {
    #[error("{path}: {detail}")]
    Read { path: String, detail: String },
    #[error("{path}: {detail}")]
    Format { path: String, detail: String },
}

/// Reads a `camera_from_lidar` from `path`.
pub fn read_extrinsic(path: &Path) -> Result<Se3, ExtrinsicFileError> {
    let p = path.display().to_string();
    let text = std::fs::read_to_string(path)
        .map_err(|e| ExtrinsicFileError::Read { path: p.clone(), detail: e.to_string() })?;
    parse_extrinsic(&p, &text)
}

pub fn parse_extrinsic(path: &str, text: &str) -> Result<Se3, ExtrinsicFileError> {
    let fmt = |detail: String| ExtrinsicFileError::Format { path: path.to_string(), detail };
    let numbers: Vec<f64> = if text.trim_start().starts_with('{') {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| fmt(format!("not valid JSON: {e}")))?;
        let m = v.get("camera_from_lidar").ok_or_else(|| fmt("JSON without a \"camera_from_lidar\" key".into()))?;
        let m = m.get("matrix").unwrap_or(m);
        let rows =
            m.as_array().ok_or_else(|| fmt("camera_from_lidar must be a 4x4 array (or {\"matrix\": 4x4})".into()))?;
        rows.iter()
            .flat_map(|r| r.as_array().cloned().unwrap_or_default())
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect()
    } else {
        // `#` starts a comment that runs to the end of its line.
        text.lines()
            .flat_map(|l| l.split('#').next().unwrap_or("").split(|c: char| c.is_whitespace() || c == ','))
            .filter(|t| !t.is_empty())
            .map(|t| t.parse::<f64>().map_err(|_| fmt(format!("{t:?} is not a number"))))
            .collect::<Result<_, _>>()?
    };
    let m = match numbers.len() {
        12 => {
            let mut v = numbers.clone();
            v.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
            Matrix4::from_row_slice(&v)
        }
        16 => Matrix4::from_row_slice(&numbers),
        n => return Err(fmt(format!("{n} numbers; expected 12 (3x4) or 16 (4x4), row-major"))),
    };
    Se3::from_matrix4(&m).map_err(|e| fmt(format!("not a rigid transform: {e}")))
}

/// Parses an init spec against the recording's reference.
pub fn parse_init(spec: &str, reference: Option<Se3>, seed: u64) -> anyhow::Result<Se3> {
    let need_ref =
        || reference.context("this recording has no reference extrinsic: give --init file:PATH or identity-axes");
    if let Some(path) = spec.strip_prefix("file:") {
        return Ok(read_extrinsic(std::path::Path::new(path))?);
    }
    if spec == "reference" {
        return need_ref();
    }
    if let Some(range) = spec.strip_prefix("reference+perturb:") {
        let range = PerturbRange::parse(range).map_err(anyhow::Error::msg).context("--init reference+perturb:DEG,M")?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        return Ok(sample_perturbation(&mut rng, range).apply(&need_ref()?));
    }
    // Two draws composed: the paper's 2*[±DEG, ±M] (what `eval --double` draws).
    if let Some(range) = spec.strip_prefix("reference+perturb2:") {
        let range =
            PerturbRange::parse(range).map_err(anyhow::Error::msg).context("--init reference+perturb2:DEG,M")?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let a = sample_perturbation(&mut rng, range).to_se3();
        return Ok(sample_perturbation(&mut rng, range).to_se3() * a * need_ref()?);
    }
    if spec == "identity-axes" {
        let r = Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
        return Ok(Se3::from_rt(&r, &Vector3::zeros())?);
    }
    // A bare path is a file (deploy files and `overlay --extrinsic` have always taken one).
    let path = std::path::Path::new(spec);
    if path.is_file() {
        return Ok(read_extrinsic(path)?);
    }
    anyhow::bail!("unknown extrinsic {spec:?}: expected file:PATH (or the path of an existing file), reference, reference+perturb:DEG,M, reference+perturb2:DEG,M or identity-axes")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_forms_parse_and_bad_ones_explain() {
        let id = "1 0 0 0.5\n0 1 0 0\n0 0 1 0";
        assert!((parse_extrinsic("a", id).unwrap().translation().x - 0.5).abs() < 1e-12);
        let j = r#"{"camera_from_lidar": {"matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0.2],[0,0,0,1]]}}"#;
        assert!((parse_extrinsic("b", j).unwrap().translation().z - 0.2).abs() < 1e-12);
        let e = parse_extrinsic("c.txt", "1 2 3").unwrap_err().to_string();
        assert!(e.contains("c.txt") && e.contains("3 numbers"), "{e}");
        let e = parse_extrinsic("d.txt", "2 0 0 0 0 1 0 0 0 0 1 0").unwrap_err().to_string();
        assert!(e.contains("not a rigid transform"), "{e}");
        // Bug caught: a commented guess file refused with '"#" is not a number'.
        let commented = "# from the drawing\n1 0 0 0.5 # x\n0 1 0 0\n0 0 1 0 # ,2 3\n";
        assert!((parse_extrinsic("e", commented).unwrap().translation().x - 0.5).abs() < 1e-12);
    }

    /// `reference+perturb2` is the composition `eval --double` draws (same seed, same two
    /// draws, second applied after the first): catches a swapped order or a reseeded draw.
    #[test]
    fn perturb2_composes_two_draws_like_eval_double() {
        let reference = Se3::from_euler_zyx_deg([-90.0, 0.0, -90.0], Vector3::new(0.1, -0.2, 0.3));
        let got = parse_init("reference+perturb2:5,0.5", Some(reference), 7).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let range = PerturbRange::new(5.0, 0.5);
        let a = sample_perturbation(&mut rng, range).to_se3();
        let want = sample_perturbation(&mut rng, range).to_se3() * a * reference;
        let d = got.inverse() * want;
        assert!(d.translation().norm() < 1e-12 && d.rotation().angle() < 1e-12);
        let single = parse_init("reference+perturb:5,0.5", Some(reference), 7).unwrap();
        assert!((single.inverse() * got).rotation().angle() > 1e-6);
        assert!(parse_init("reference+perturb2:5", Some(reference), 7).is_err());
        // A bare path is read as file:PATH; a word that is neither a form nor a file is refused
        // with the forms listed.
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("guess.txt");
        std::fs::write(&f, "1 0 0 0.5\n0 1 0 0\n0 0 1 0\n").unwrap();
        let bare = parse_init(f.to_str().unwrap(), None, 0).unwrap();
        assert!((bare.translation().x - 0.5).abs() < 1e-12);
        let e = parse_init("refrence", Some(reference), 0).unwrap_err().to_string();
        assert!(e.contains("unknown extrinsic") && e.contains("reference+perturb2:DEG,M"), "{e}");
    }
}
