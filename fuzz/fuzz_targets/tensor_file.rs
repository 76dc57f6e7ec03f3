//! Arbitrary bytes as a safetensors weights or checkpoint file: parsed, the
//! model card read, every array looked up; nothing may panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use preco_policy::weights::config_from_file;
use preco_policy::TensorFile;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.safetensors");
    let Ok(f) = TensorFile::from_bytes(data, path) else {
        return;
    };
    if let Ok(config) = config_from_file(&f, path) {
        let _ = config.validate();
    }
    for (name, a) in &f.arrays {
        let _ = f.f32(name, &a.shape, path);
        let _ = f.f64(name, &a.shape, path);
        let _ = f.i64(name, &a.shape, path);
    }
    let _ = f.to_bytes();
});
