//! `ts2c_server::fuzzing::checkpoint_files` under libFuzzer.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| ts2c_server::fuzzing::checkpoint_files(data));
