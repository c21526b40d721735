//! CSV reader: any bytes give a trace or a named error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(t) = impactometer::ingest::csv(data, None, Some(1e5)) {
        let _ = t.validate();
    }
    let _ = impactometer::ingest::csv(data, Some(5e4), None);
});
