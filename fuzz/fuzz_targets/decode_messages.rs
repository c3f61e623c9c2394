//! Every message decoder (ROS 2 CDR and Foxglove protobuf) and image decoder on
//! arbitrary bytes: errors are fine, panics and aborts are bugs.
#![no_main]

use libfuzzer_sys::fuzz_target;
use semlaps_core::io::mcap::{compressed, decode_color, decode_depth, foxglove, ros};

fuzz_target!(|data: &[u8]| {
    for im in [ros::image(data).ok(), foxglove::raw_image(data).ok()].into_iter().flatten() {
        let _ = decode_color(&im);
        let _ = decode_depth(&im);
    }
    for im in [ros::compressed_image(data).ok(), foxglove::compressed_image(data).ok()].into_iter().flatten() {
        let _ = compressed::decode_color(&im);
        let _ = compressed::decode_depth(&im);
    }
    // The depth codecs straight on the input (a fuzzer rarely spells out a format string).
    for format in ["16UC1; compressedDepth rvl", "32FC1; compressedDepth rvl", "32FC1; compressedDepth png"] {
        let header = ros::Header { stamp: 0, frame_id: String::new() };
        let _ = compressed::decode_depth(&ros::CompressedImage { header, format: format.into(), data });
    }
    let _ = ros::camera_info(data);
    let _ = ros::tf_message(data);
    let _ = ros::pose_stamped(data);
    let _ = ros::odometry(data);
    let _ = foxglove::camera_calibration(data);
    let _ = foxglove::frame_transforms(data);
});
