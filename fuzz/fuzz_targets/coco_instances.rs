//! COCO instances files: parsing, and each annotation's segmentation decoded at its
//! image's size, as submission does.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(dataset) = la3d_formats::coco::parse_instances("fuzz.json", data) else {
        return;
    };
    for a in &dataset.annotations {
        let Some(image) = dataset.images.iter().find(|i| i.id == a.image_id) else {
            continue;
        };
        if let Some(seg) = &a.segmentation {
            let _ = la3d_formats::mask::decode_segmentation(seg, image.height, image.width);
        }
    }
});
