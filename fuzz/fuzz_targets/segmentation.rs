//! One segmentation (polygons, uncompressed or compressed RLE) decoded and rasterised at a
//! size from the input, as the pipeline does.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 4 {
        return;
    }
    // The image size comes from the input too, kept to what a mask may be.
    let height = u32::from(u16::from_le_bytes([data[0], data[1]]) % 2048);
    let width = u32::from(u16::from_le_bytes([data[2], data[3]]) % 2048);
    let Ok(text) = std::str::from_utf8(&data[4..]) else {
        return;
    };
    let json = la3d_formats::scenarios::one_annotation_instances(width, height, text);
    let Ok(dataset) = la3d_formats::coco::parse_instances("fuzz.json", json.as_bytes()) else {
        return;
    };
    for a in &dataset.annotations {
        if let Some(seg) = &a.segmentation {
            if let Ok(rle) = la3d_formats::mask::decode_segmentation(seg, height, width) {
                let _ = rle.to_mask();
            }
        }
    }
});
