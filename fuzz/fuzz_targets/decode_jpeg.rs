//! Any bytes named `.jpg`: decoding (and the header probe) returns a frame or an error, never
//! panics, aborts or allocates past the frame limit.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.jpg");
    if let Ok(frame) = compass_loader::decode::decode_bytes(path, data) {
        assert_eq!(frame.pixels.len(), frame.height * frame.width * frame.channels);
    }
});
