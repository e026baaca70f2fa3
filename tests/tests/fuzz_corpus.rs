//! Replays the committed fuzz corpus (`fuzz/corpus/<target>/`, the seeds and
//! every input the fuzzers kept) through the same entry points the fuzz
//! targets call (`ts2c_server::fuzzing`): none may panic. Runs in the normal
//! suite, so a crash found once stays fixed.

use std::path::Path;

use ts2c_server::fuzzing::TARGETS;

#[test]
fn every_kept_fuzz_input_is_decoded_without_a_panic() {
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    for (name, decode) in TARGETS {
        let dir = corpus.join(name);
        let mut inputs: Vec<_> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e} (every target keeps a corpus)", dir.display()))
            .map(|e| e.expect("corpus entry").path())
            .collect();
        inputs.sort();
        assert!(!inputs.is_empty(), "{name}: no inputs in {}", dir.display());
        for input in &inputs {
            let bytes = std::fs::read(input).expect("corpus file");
            let replay = std::panic::catch_unwind(|| decode(&bytes));
            assert!(replay.is_ok(), "{name}: {} panicked", input.display());
        }
        eprintln!("{name}: {} inputs", inputs.len());
    }
}
