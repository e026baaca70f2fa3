//! `ts2c_server::fuzzing::decide_request` under libFuzzer.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| ts2c_server::fuzzing::decide_request(data));
