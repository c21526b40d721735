//! Fixtures shared by every test area: the shipped maps (parsed once per test binary) and the
//! files under `tests/fixtures/`; the HTTP helpers in [`http`].
#![allow(dead_code)]

use std::sync::OnceLock;

use impactometer::maps::MapFile;
use impactometer::strategy::map::StrategyMap;

#[cfg(feature = "server")]
mod http;
#[cfg(feature = "server")]
pub use http::*;
#[cfg(feature = "server")]
pub mod live;
#[cfg(feature = "server")]
pub mod tls;

/// The shipped reference map (`maps/reference.json`), id `reference`.
pub fn reference() -> MapFile {
    static MAP: OnceLock<MapFile> = OnceLock::new();
    MAP.get_or_init(|| {
        MapFile::from_bytes(
            &std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/maps/reference.json")).unwrap(),
            "reference",
        )
        .unwrap()
    })
    .clone()
}

/// A file of `tests/fixtures/`.
pub fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(format!(
        "{}/tests/fixtures/{name}",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
}

/// The shipped reference rig's strategy map (`maps/strategies/reference.json`).
pub fn strategy_map() -> StrategyMap {
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/maps/strategies/reference.json"
    ))
    .unwrap();
    StrategyMap::from_bytes(&bytes, "strategy").unwrap()
}

/// Every strategy map shipped in maps/strategies/ (as `serve` loads them).
pub fn strategy_maps() -> Vec<StrategyMap> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/strategies");
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    files
        .iter()
        .map(|f| {
            StrategyMap::from_bytes(&std::fs::read(f).unwrap(), &f.display().to_string()).unwrap()
        })
        .collect()
}
