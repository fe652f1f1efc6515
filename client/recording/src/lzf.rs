//! LZF, the compression of PCD's `binary_compressed` data (liblzf's format, which PCL
//! embeds): [`decompress`] with the exact output length, rejecting any corrupt stream.
//!
//! The tests decode streams written by liblzf itself (`client/recording/tests/fixtures/lzf/`).

/// An LZF stream cannot expand by more than this factor (a 3-byte back-reference yields at
/// most 264 bytes).
pub const MAX_EXPANSION: u64 = 88;

/// A corrupt LZF stream: where and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("byte {offset} of the LZF stream: {reason}")]
pub struct LzfError {
    /// Offset in the compressed input of the offending control byte (or of its end).
    pub offset: usize,
    /// What is wrong.
    pub reason: String,
}

/// Decompresses an LZF stream (liblzf's format, as PCL's `binary_compressed` uses) that must
/// decompress to exactly `out_len` bytes.
///
/// Format: a control byte `c`; if `c < 32`, `c + 1` literal bytes follow; otherwise it is a
/// back-reference of length `(c >> 5) + 2` (if `c >> 5 == 7`, the next byte is added to the
/// length) and offset `((c & 31) << 8) + next byte + 1` back from the end of the output;
/// overlapping copies repeat bytes.
///
/// Never reads outside `input`, never writes more than `out_len` bytes, and never refers
/// before the start of the output.
///
/// # Errors
/// [`LzfError`] naming the control byte of the first bad instruction, or the end of the
/// input if the output is shorter than `out_len`.
pub fn decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, LzfError> {
    let mut out: Vec<u8> = Vec::with_capacity(out_len);
    let mut ip = 0usize;
    let fail = |offset: usize, reason: String| LzfError { offset, reason };
    while let Some(&ctrl) = input.get(ip) {
        let at = ip;
        ip += 1;
        let (len, source) = if ctrl < 32 {
            let len = usize::from(ctrl) + 1;
            let Some(lit) = input.get(ip..ip.saturating_add(len)) else {
                return Err(fail(
                    at,
                    format!(
                        "literal run of {len} bytes passes the end of the input ({} bytes)",
                        input.len()
                    ),
                ));
            };
            ip += len;
            (len, Source::Literal(lit))
        } else {
            let mut len = usize::from(ctrl >> 5);
            if len == 7 {
                let Some(&extra) = input.get(ip) else {
                    return Err(fail(at, "back-reference length byte is missing".to_owned()));
                };
                len += usize::from(extra);
                ip += 1;
            }
            len += 2;
            let Some(&low) = input.get(ip) else {
                return Err(fail(at, "back-reference offset byte is missing".to_owned()));
            };
            ip += 1;
            let distance = (usize::from(ctrl & 0x1f) << 8) + usize::from(low) + 1;
            if distance > out.len() {
                return Err(fail(
                    at,
                    format!(
                        "back-reference {distance} bytes back, but only {} bytes are decoded",
                        out.len()
                    ),
                ));
            }
            (len, Source::Back { distance })
        };
        if len > out_len - out.len() {
            return Err(fail(
                at,
                format!("output would exceed the declared {out_len} bytes"),
            ));
        }
        match source {
            Source::Literal(lit) => out.extend_from_slice(lit),
            Source::Back { distance } => {
                let start = out.len() - distance;
                for k in start..start + len {
                    // `k < out.len()` always holds: out grows by one byte per step.
                    let Some(&b) = out.get(k) else {
                        return Err(fail(at, "back-reference outside the output".to_owned()));
                    };
                    out.push(b);
                }
            }
        }
    }
    if out.len() != out_len {
        return Err(fail(
            input.len(),
            format!(
                "stream ends after {} decompressed bytes, {out_len} declared",
                out.len()
            ),
        ));
    }
    Ok(out)
}

/// Where one instruction's `len` output bytes come from.
enum Source<'a> {
    /// These input bytes.
    Literal(&'a [u8]),
    /// The output `distance` bytes back from its end (overlapping copies repeat bytes).
    Back { distance: usize },
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn lzf_literals_and_references() {
        // "abc" literal, then a 6-byte overlapping copy from 3 back: "abcabcabc".
        let input = [2, b'a', b'b', b'c', 4 << 5, 2];
        assert_eq!(decompress(&input, 9).unwrap(), b"abcabcabc");
        // Long reference: length 7 + 3 + 2 = 12 from 1 back.
        let input = [0, b'z', 7 << 5, 3, 0];
        assert_eq!(decompress(&input, 13).unwrap(), vec![b'z'; 13]);
        assert!(decompress(&[], 0).unwrap().is_empty());
    }

    #[test]
    fn lzf_rejects_corruption() {
        let e = decompress(&[5, 1, 2], 6).unwrap_err();
        assert_eq!(e.offset, 0);
        let e = decompress(&[0, 1, 1 << 5, 5], 10).unwrap_err();
        assert_eq!(e.offset, 2, "{e}");
        assert!(e.reason.contains("back"), "{e}");
        let e = decompress(&[0, 1, 7 << 5], 10).unwrap_err();
        assert!(e.reason.contains("length byte"), "{e}");
        let e = decompress(&[0, 1, 1 << 5], 10).unwrap_err();
        assert!(e.reason.contains("offset byte"), "{e}");
        let e = decompress(&[1, 1, 2], 1).unwrap_err();
        assert!(e.reason.contains("exceed"), "{e}");
        let e = decompress(&[0, 1, 1 << 5, 0], 2).unwrap_err();
        assert!(e.reason.contains("exceed"), "{e}");
        let e = decompress(&[0, 1], 2).unwrap_err();
        assert_eq!(e.offset, 2);
        // Every prefix of a valid stream fails cleanly.
        let input = [2, b'a', b'b', b'c', 7 << 5, 1, 2, 0, b'x'];
        let full = decompress(&input, 14).unwrap();
        assert_eq!(full, b"abcabcabcabcax");
        for cut in 0..input.len() {
            assert!(decompress(&input[..cut], 14).is_err());
        }
    }
}
