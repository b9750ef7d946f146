//! Opening a model: CRC-32 over the whole blob, header decode, and in-place tensor resolution.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use speal_core::tensor::DType;
use speal_core::{Model, ModelConfig};
use speal_exporter::blob::{AlignedBytes, random_blob};

fn open(c: &mut Criterion) {
    let mut g = c.benchmark_group("model_open");
    for (name, config) in [
        (
            "geotransformer-3dmatch",
            ModelConfig::geotransformer_3dmatch(),
        ),
        ("speal-kitti", ModelConfig::speal_kitti()),
    ] {
        let blob = AlignedBytes::copy_from(&random_blob(&config, DType::F32, 1).unwrap());
        g.throughput(Throughput::Bytes(blob.as_slice().len() as u64));
        g.sample_size(10);
        g.bench_function(name, |b| {
            b.iter(|| Model::open(std::hint::black_box(blob.as_slice())).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, open);
criterion_main!(benches);
