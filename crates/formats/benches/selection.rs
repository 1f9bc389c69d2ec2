//! Object selection per annotation, on a synthetic file of COCO train's shape:
//! `cargo bench -p la3d-formats`. `runs` is what a submission does (measures on the run
//! lengths, a bitmap of the object's window only); `bitmap` decodes the whole image's mask
//! per object first, as submissions did before, for comparison.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use la3d_formats::coco::{parse_instances, Dataset};
use la3d_formats::mask::decode_segmentation;
use la3d_formats::scenarios::synthetic_instances_json;
use la3d_formats::selection::{opened_area, select, SelectionRules};

fn dataset() -> Dataset {
    let seed = 7;
    eprintln!("seed {seed}");
    let bytes = synthetic_instances_json(400, 7, 30, seed);
    match parse_instances("synthetic", &bytes) {
        Ok(d) => d,
        Err(e) => panic!("the synthetic file does not parse: {e}"),
    }
}

fn selection(c: &mut Criterion) {
    let coco = dataset();
    let rules = SelectionRules::default();
    let pairs: Vec<_> = coco
        .annotations
        .iter()
        .filter_map(|a| {
            let image = coco.images.iter().find(|i| i.id == a.image_id)?;
            Some((a, image))
        })
        .collect();
    let mut g = c.benchmark_group("selection");
    g.sample_size(10);
    g.throughput(Throughput::Elements(pairs.len() as u64));
    g.bench_function("runs", |b| {
        b.iter(|| {
            for (a, image) in &pairs {
                black_box(select(a, image, &rules));
            }
        })
    });
    g.bench_function("bitmap", |b| {
        b.iter(|| {
            for (a, image) in &pairs {
                let Some(s) = &a.segmentation else { continue };
                let Ok(rle) = decode_segmentation(s, image.height, image.width) else {
                    continue;
                };
                let mask = rle.to_mask();
                black_box((
                    mask.vertical_extent(),
                    mask.area(),
                    mask.border_band_count(rules.border_band_px),
                    opened_area(&mask, rules.upscale, rules.opening_px),
                ));
            }
        })
    });
    g.finish();
}

criterion_group!(benches, selection);
criterion_main!(benches);
