//! LZF decompression, as used by PCD `binary_compressed`. Written here because the one LZF
//! crate is deprecated; 40 lines, every read and write bounds-checked (and fuzzed: `fuzz/`).

/// Decompresses `input` into exactly `expected_len` bytes.
pub fn decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, String> {
    let mut out: Vec<u8> = Vec::with_capacity(expected_len);
    let mut ip = 0;
    while ip < input.len() {
        let ctrl = usize::from(input[ip]);
        ip += 1;
        if ctrl < 32 {
            let run = ctrl + 1;
            if ip + run > input.len() {
                return Err(format!("literal run of {run} bytes at offset {} passes the end of the data", ip - 1));
            }
            if out.len() + run > expected_len {
                return Err(format!("data decompresses to more than the {expected_len} bytes the header says"));
            }
            out.extend_from_slice(&input[ip..ip + run]);
            ip += run;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let extra = *input.get(ip).ok_or("back-reference length cut off at the end of the data")?;
                len += usize::from(extra);
                ip += 1;
            }
            let low = *input.get(ip).ok_or("back-reference offset cut off at the end of the data")?;
            ip += 1;
            let back = ((ctrl & 0x1f) << 8) + usize::from(low) + 1;
            if back > out.len() {
                return Err(format!("back-reference {back} bytes behind output position {}", out.len()));
            }
            let len = len + 2;
            if out.len() + len > expected_len {
                return Err(format!("data decompresses to more than the {expected_len} bytes the header says"));
            }
            let start = out.len() - back;
            for i in 0..len {
                let b = out[start + i];
                out.push(b);
            }
        }
    }
    if out.len() != expected_len {
        return Err(format!("data decompresses to {} bytes, the header says {expected_len}", out.len()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literal_and_backreference() {
        // "abc" literal, then a back-reference of length 5 (ctrl len field 3) at distance 3.
        let data = [2, b'a', b'b', b'c', (3 << 5), 2];
        assert_eq!(decompress(&data, 8).unwrap(), b"abcabcab");
    }

    #[test]
    fn corrupt_streams_are_errors() {
        assert!(decompress(&[5, b'a'], 6).unwrap_err().contains("passes the end"));
        assert!(decompress(&[(3 << 5), 9], 5).unwrap_err().contains("back-reference"));
        assert!(decompress(&[0, b'a'], 3).unwrap_err().contains("header says 3"));
        assert!(decompress(&[0xE0], 10).is_err());
    }
}
