//! Criterion benchmarks of speal-core (`cargo bench -p speal-benches`). Each bench file times one
//! stage of the pipeline; the shared inputs live in `../shared/data/bench`.
