//! Criterion benchmark: environment steps (30 substeps each) of `bench25` in
//! Walker-v0 under the reference sine schedule, on one core.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use preco_sim::bench::{run_sine, walker_bench25};

fn sim_step(c: &mut Criterion) {
    let (mut sim, robot) = walker_bench25();
    let mut g = c.benchmark_group("walker_bench25");
    g.throughput(Throughput::Elements(100));
    g.bench_function("100_env_steps", |b| {
        b.iter(|| run_sine(&mut sim, robot, 100, 500))
    });
    g.finish();
}

criterion_group!(benches, sim_step);
criterion_main!(benches);
