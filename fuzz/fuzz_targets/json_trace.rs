//! The JSON trace body: any bytes parse to a trace (then validate) or fail with an error;
//! the sample arrays are capped while parsing.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(t) = serde_json::from_slice::<impactometer::identify::TraceInput>(data) {
        let _ = t.validate();
    }
});
