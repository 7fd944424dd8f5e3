//! PCD point clouds (ascii, binary, binary_compressed with LZF). Fields x, y, z are
//! required; intensity is taken from `intensity`, `i` or `reflectance` when present.

use super::{drop_nonfinite, lzf, SourceError};
use ipc_schemas::PointXYZI;
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    F,
    I,
    U,
}

#[derive(Debug, Clone)]
struct Field {
    name: String,
    size: usize,
    kind: Kind,
    count: usize,
}

/// Reads a PCD file: the finite points and how many non-finite ones were dropped.
pub fn read_pcd(path: &Path) -> Result<(Vec<PointXYZI>, usize), SourceError> {
    let bytes = std::fs::read(path).map_err(|e| SourceError::io(path, &e))?;
    parse_pcd(path, &bytes)
}

/// Parses PCD bytes (`path` names the file in errors).
pub fn parse_pcd(path: &Path, bytes: &[u8]) -> Result<(Vec<PointXYZI>, usize), SourceError> {
    let err = |detail: String| SourceError::Pcd { path: path.to_path_buf(), detail };
    let mut pos = 0;
    let mut names: Vec<String> = Vec::new();
    let (mut sizes, mut types, mut counts): (Vec<String>, Vec<String>, Vec<String>) = (vec![], vec![], vec![]);
    let (mut width, mut height, mut points_n): (Option<usize>, Option<usize>, Option<usize>) = (None, None, None);
    let data_kind;
    let mut line_no = 0;
    loop {
        let Some(end) = bytes[pos..].iter().position(|b| *b == b'\n') else {
            return Err(err("header ends before a DATA line".into()));
        };
        line_no += 1;
        let line = std::str::from_utf8(&bytes[pos..pos + end])
            .map_err(|_| err(format!("header line {line_no} is not text")))?;
        pos += end + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or_default().to_ascii_uppercase();
        let rest: Vec<String> = it.map(str::to_string).collect();
        let one = |what: &str| -> Result<usize, SourceError> {
            rest.first()
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| err(format!("header line {line_no}: {what} needs a whole number, got {rest:?}")))
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => names = rest,
            "SIZE" => sizes = rest,
            "TYPE" => types = rest,
            "COUNT" => counts = rest,
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points_n = Some(one("POINTS")?),
            "DATA" => {
                data_kind = rest.first().cloned().unwrap_or_default();
                break;
            }
            other => return Err(err(format!("header line {line_no}: unknown keyword {other:?}"))),
        }
    }
    if names.is_empty() {
        return Err(err("no FIELDS line in the header".into()));
    }
    if sizes.len() != names.len() || types.len() != names.len() {
        return Err(err(format!(
            "FIELDS has {} names but SIZE {} and TYPE {} entries",
            names.len(),
            sizes.len(),
            types.len()
        )));
    }
    if counts.is_empty() {
        counts = vec!["1".into(); names.len()];
    }
    if counts.len() != names.len() {
        return Err(err(format!("FIELDS has {} names but COUNT {} entries", names.len(), counts.len())));
    }
    let mut fields = Vec::with_capacity(names.len());
    for i in 0..names.len() {
        let name = names[i].clone();
        let kind = match types[i].as_str() {
            "F" => Kind::F,
            "I" => Kind::I,
            "U" => Kind::U,
            t => return Err(err(format!("field {name:?} has unknown TYPE {t:?} (expected F, I or U)"))),
        };
        let size: usize =
            sizes[i].parse().map_err(|_| err(format!("field {name:?} has SIZE {:?}, not a number", sizes[i])))?;
        let valid = match kind {
            Kind::F => size == 4 || size == 8,
            _ => matches!(size, 1 | 2 | 4 | 8),
        };
        if !valid {
            return Err(err(format!(
                "field {name:?} has TYPE {} with SIZE {size}, which PCD does not define",
                types[i]
            )));
        }
        let count: usize = counts[i]
            .parse()
            .ok()
            .filter(|c| (1..=4096).contains(c))
            .ok_or_else(|| err(format!("field {name:?} has COUNT {:?}", counts[i])))?;
        fields.push(Field { name, size, kind, count });
    }
    let find = |names: &[&str]| fields.iter().position(|f| names.contains(&f.name.as_str()));
    let (Some(ix), Some(iy), Some(iz)) = (find(&["x"]), find(&["y"]), find(&["z"])) else {
        return Err(err(format!("fields {names:?} lack x, y or z")));
    };
    let ii = find(&["intensity", "i", "reflectance"]);
    let n = match (points_n, width, height) {
        (Some(p), _, _) => p,
        (None, Some(w), Some(h)) => w.checked_mul(h).ok_or_else(|| err("WIDTH x HEIGHT overflows".into()))?,
        _ => return Err(err("header gives neither POINTS nor WIDTH and HEIGHT".into())),
    };
    if n > 50_000_000 {
        return Err(err(format!("{n} points is beyond any LiDAR scan (limit 50 million)")));
    }
    let record: usize = fields.iter().map(|f| f.size * f.count).sum();
    let data = &bytes[pos..];
    let mut points = Vec::with_capacity(n);
    let pick = |i: usize| (i, ii);
    let _ = pick;
    match data_kind.as_str() {
        "ascii" => {
            let text = std::str::from_utf8(data).map_err(|_| err("ascii data is not text".into()))?;
            let mut offsets = Vec::with_capacity(fields.len());
            let mut acc = 0;
            for f in &fields {
                offsets.push(acc);
                acc += f.count;
            }
            for (k, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
                if k >= n {
                    break;
                }
                let vals: Vec<&str> = line.split_whitespace().collect();
                if vals.len() != acc {
                    return Err(err(format!("data line {} has {} values, expected {acc}", k + 1, vals.len())));
                }
                let get = |fi: usize| -> Result<f32, SourceError> {
                    let s = vals[offsets[fi]];
                    // "nan" parses as NaN: dropped below and counted.
                    s.parse::<f64>().map(|v| v as f32).map_err(|_| {
                        err(format!("data line {}: {s:?} in field {:?} is not a number", k + 1, fields[fi].name))
                    })
                };
                let intensity = ii.map_or(Ok(0.0), get)?;
                points.push(PointXYZI::new(get(ix)?, get(iy)?, get(iz)?, intensity));
            }
            if points.len() != n {
                return Err(err(format!("ascii data has {} points, the header says {n}", points.len())));
            }
        }
        "binary" => {
            let need = n * record;
            if data.len() < need {
                return Err(err(format!(
                    "binary data is {} bytes, {n} points of {record} bytes need {need} (truncated)",
                    data.len()
                )));
            }
            let off = |fi: usize| fields[..fi].iter().map(|f| f.size * f.count).sum::<usize>();
            let (ox, oy, oz) = (off(ix), off(iy), off(iz));
            let oi = ii.map(off);
            for r in data[..need].chunks_exact(record) {
                let intensity = match (ii, oi) {
                    (Some(fi), Some(o)) => value(&r[o..], &fields[fi]),
                    _ => 0.0,
                };
                points.push(PointXYZI::new(
                    value(&r[ox..], &fields[ix]),
                    value(&r[oy..], &fields[iy]),
                    value(&r[oz..], &fields[iz]),
                    intensity,
                ));
            }
        }
        "binary_compressed" => {
            if data.len() < 8 {
                return Err(err("binary_compressed data lacks its 8-byte size header".into()));
            }
            let compressed = u32::from_le_bytes([data[0], data[1], data[2], data[3]]) as usize;
            let raw_len = u32::from_le_bytes([data[4], data[5], data[6], data[7]]) as usize;
            if data.len() - 8 < compressed {
                return Err(err(format!(
                    "compressed block says {compressed} bytes, the file has {} (truncated)",
                    data.len() - 8
                )));
            }
            if raw_len != n * record {
                return Err(err(format!("uncompressed size {raw_len} does not match {n} points of {record} bytes")));
            }
            let raw = lzf::decompress(&data[8..8 + compressed], raw_len)
                .map_err(|e| err(format!("LZF data is corrupt: {e}")))?;
            // Column-major: all values of field 0, then field 1, ...
            let col = |fi: usize| fields[..fi].iter().map(|f| f.size * f.count).sum::<usize>() * n;
            let (cx, cy, cz) = (col(ix), col(iy), col(iz));
            let ci = ii.map(col);
            for k in 0..n {
                let at = |c: usize, fi: usize| value(&raw[c + k * fields[fi].size * fields[fi].count..], &fields[fi]);
                let intensity = match (ii, ci) {
                    (Some(fi), Some(c)) => at(c, fi),
                    _ => 0.0,
                };
                points.push(PointXYZI::new(at(cx, ix), at(cy, iy), at(cz, iz), intensity));
            }
        }
        other => return Err(err(format!("unknown DATA kind {other:?} (expected ascii, binary or binary_compressed)"))),
    }
    let dropped = drop_nonfinite(&mut points);
    Ok((points, dropped))
}

/// The first value of a field at the start of `b` (little-endian), as f32.
fn value(b: &[u8], f: &Field) -> f32 {
    match (f.kind, f.size) {
        (Kind::F, 4) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        (Kind::F, 8) => f64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])) as f32,
        (Kind::U, 1) => f32::from(b[0]),
        (Kind::U, 2) => f32::from(u16::from_le_bytes([b[0], b[1]])),
        (Kind::U, 4) => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        (Kind::U, 8) => u64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])) as f32,
        (Kind::I, 1) => f32::from(b[0] as i8),
        (Kind::I, 2) => f32::from(i16::from_le_bytes([b[0], b[1]])),
        (Kind::I, 4) => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        (Kind::I, 8) => i64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])) as f32,
        _ => f32::NAN,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(data: &str, n: usize) -> String {
        format!("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")
    }

    #[test]
    fn ascii_with_nan_drops_and_counts() {
        let text = header("ascii", 3) + "1 2 3 4\nnan 2 3 4\n5 6 7 8\n";
        let (pts, dropped) = parse_pcd(Path::new("a.pcd"), text.as_bytes()).unwrap();
        assert_eq!(pts.len(), 2);
        assert_eq!(dropped, 1);
        assert_eq!(pts[1], PointXYZI::new(5.0, 6.0, 7.0, 8.0));
    }

    #[test]
    fn binary_round_trip_and_truncation() {
        let mut bytes = header("binary", 2).into_bytes();
        for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let (pts, _) = parse_pcd(Path::new("b.pcd"), &bytes).unwrap();
        assert_eq!(pts[1], PointXYZI::new(5.0, 6.0, 7.0, 8.0));
        let e = parse_pcd(Path::new("b.pcd"), &bytes[..bytes.len() - 3]).unwrap_err().to_string();
        assert!(e.contains("b.pcd") && e.contains("truncated"), "{e}");
    }

    /// Catches a column-major layout read as row-major.
    #[test]
    fn binary_compressed_is_column_major() {
        let mut raw = Vec::new();
        for col in [[1.0f32, 5.0], [2.0, 6.0], [3.0, 7.0], [4.0, 8.0]] {
            for v in col {
                raw.extend_from_slice(&v.to_le_bytes());
            }
        }
        // Store as one literal run (LZF literal runs are at most 32 bytes).
        let mut lz = Vec::new();
        for chunk in raw.chunks(32) {
            lz.push((chunk.len() - 1) as u8);
            lz.extend_from_slice(chunk);
        }
        let mut bytes = header("binary_compressed", 2).into_bytes();
        bytes.extend_from_slice(&(lz.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&(raw.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&lz);
        let (pts, _) = parse_pcd(Path::new("c.pcd"), &bytes).unwrap();
        assert_eq!(pts, vec![PointXYZI::new(1.0, 2.0, 3.0, 4.0), PointXYZI::new(5.0, 6.0, 7.0, 8.0)]);
    }

    #[test]
    fn unknown_field_type_names_the_field() {
        let text = header("ascii", 1).replace("TYPE F F F F", "TYPE F F F Q") + "1 2 3 4\n";
        let e = parse_pcd(Path::new("d.pcd"), text.as_bytes()).unwrap_err().to_string();
        assert!(e.contains("d.pcd") && e.contains("\"intensity\"") && e.contains("unknown TYPE \"Q\""), "{e}");
        let text = header("ascii", 1).replace("SIZE 4 4 4 4", "SIZE 4 4 4 3") + "1 2 3 4\n";
        assert!(parse_pcd(Path::new("d.pcd"), text.as_bytes()).unwrap_err().to_string().contains("SIZE 3"));
        let text = header("ascii", 1).replace("FIELDS x y z", "FIELDS a b c");
        assert!(parse_pcd(Path::new("d.pcd"), text.as_bytes()).unwrap_err().to_string().contains("lack x, y or z"));
    }
}
