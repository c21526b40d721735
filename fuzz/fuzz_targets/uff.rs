//! UFF 58/58b reader: any bytes give a trace or a named error, never a panic or a huge
//! allocation (libFuzzer's -rss_limit_mb and -malloc_limit_mb catch the latter).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(t) = impactometer::ingest::uff(data, Some(1e5)) {
        let _ = t.validate();
    }
});
