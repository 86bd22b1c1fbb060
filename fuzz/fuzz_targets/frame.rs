//! Fuzzes the `Frame` decoder and the range image conversion: arbitrary bytes decoded as a `Frame` proto, then
//! counted, converted to points and typed. Errors are expected; panics are bugs.
#![no_main]

use calico_data::waymo::proto::Frame;
use calico_data::waymo::{PointConverter, PointOptions, WaymoFrame};
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    let Ok(frame) = Frame::decode(data) else { return };
    let mut converter = PointConverter::new();
    let _ = converter.count(&frame);
    let _ = WaymoFrame::from_proto(&frame, &PointOptions::official(), &mut converter);
});
