//! The sample blocks of the streaming protocol (`/v1/stream`), decoded from a frame's bytes:
//! a text frame holds a JSON array of numbers, a binary frame little-endian f32 values. Both
//! are interleaved by channel (f0, a0, f1, a1, ...). Pure functions, so that the decoder is
//! fuzzed and tested without a socket.

/// Why a block was refused; the stream closes with 1007 and this reason.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BadBlock(pub String);

fn whole(values: &[f64], channels: usize) -> Result<(), BadBlock> {
    if values.len() % channels != 0 {
        return Err(BadBlock(format!(
            "a block must hold whole samples: {} values for {channels} channels",
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(BadBlock(format!("value {i} of the block is not finite")));
    }
    Ok(())
}

/// Decodes a text block into `out` (cleared first).
pub fn decode_text(text: &str, channels: usize, out: &mut Vec<f64>) -> Result<(), BadBlock> {
    out.clear();
    let v: Vec<f64> = serde_json::from_str(text).map_err(|e| {
        BadBlock(format!(
            "a text block must be a JSON array of finite numbers: {e}"
        ))
    })?;
    out.extend(v);
    whole(out, channels.max(1))
}

/// Decodes a binary block of little-endian f32 values into `out` (cleared first).
pub fn decode_binary(bytes: &[u8], channels: usize, out: &mut Vec<f64>) -> Result<(), BadBlock> {
    out.clear();
    if bytes.len() % 4 != 0 {
        return Err(BadBlock(format!(
            "a binary block must hold little-endian f32 values: {} bytes",
            bytes.len()
        )));
    }
    out.extend(
        bytes
            .chunks_exact(4)
            .map(|w| f32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f64),
    );
    whole(out, channels.max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_decode_and_refuse_partial_samples() {
        let mut v = Vec::new();
        decode_text("[1, 2.5, -3, 4]", 2, &mut v).unwrap();
        assert_eq!(v, [1.0, 2.5, -3.0, 4.0]);
        assert!(decode_text("[1, 2, 3]", 2, &mut v).is_err());
        assert!(decode_text("[1, null]", 1, &mut v).is_err());
        let b: Vec<u8> = [1.0f32, -2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        decode_binary(&b, 1, &mut v).unwrap();
        assert_eq!(v, [1.0, -2.0]);
        assert!(decode_binary(&b[..7], 1, &mut v).is_err());
        let nan: Vec<u8> = f32::NAN.to_le_bytes().to_vec();
        assert!(decode_binary(&nan, 1, &mut v).is_err());
    }
}
