//! The authors' refinement tool's output, as la3d imports it.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| la3d_fuzz::annotator_refined(data));
