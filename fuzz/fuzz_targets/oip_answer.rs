//! Open Inference Protocol answers of a model server, JSON or with the binary tensor
//! extension (the first byte says which, the next two the JSON header's length), every
//! output read each way a capability reads one.
#![no_main]
use la3d_models::remote::Answer;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let [mode, a, b, rest @ ..] = data else {
        return;
    };
    let json_length = (mode & 1 == 1).then(|| usize::from(u16::from_le_bytes([*a, *b])));
    let Ok(answer) = Answer::decode("fuzz", rest, json_length, &[]) else {
        return;
    };
    let side = u32::from(mode >> 4) + 1;
    for name in answer.names() {
        let _ = answer.floats(name);
        let _ = answer.fp32(name);
        let _ = answer.inside(name);
        let _ = answer.bytes(name);
    }
    if answer.has("depth") {
        let _ = answer.depth(side, side);
    }
});
