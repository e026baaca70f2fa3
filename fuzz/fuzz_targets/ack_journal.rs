//! `ts2c_server::fuzzing::ack_journal` under libFuzzer.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| ts2c_server::fuzzing::ack_journal(data));
