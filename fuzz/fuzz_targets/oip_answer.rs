//! Open Inference Protocol answers of a model server, JSON or with the binary tensor
//! extension (the first byte says which, the next two the JSON header's length), every
//! output read each way a capability reads one.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::oip_answer(data));
