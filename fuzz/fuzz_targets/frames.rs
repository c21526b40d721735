//! Stream blocks: binary and text frames decode or are refused, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut out = Vec::new();
    let channels = 1 + (data.first().copied().unwrap_or(0) as usize % 2);
    let _ = impactometer::ingest::frames::decode_binary(data, channels, &mut out);
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = impactometer::ingest::frames::decode_text(text, channels, &mut out);
    }
});
