//! The canvas against OpenCV's own output (golden cases written by `tools/gen_cv2_cases.py` with the
//! opencv-python-headless that nuscenes-devkit 1.2.0 installs).

use calico_data::nuscenes::raster::Canvas;

fn unpack(hex: &str, n: usize) -> Vec<u8> {
    let bytes: Vec<u8> = (0..hex.len() / 2)
        .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
        .collect();
    (0..n).map(|k| (bytes[k / 8] >> (7 - k % 8)) & 1).collect()
}

fn points(v: &serde_json::Value) -> Vec<[i64; 2]> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| [p[0].as_i64().unwrap(), p[1].as_i64().unwrap()])
        .collect()
}

fn cases() -> serde_json::Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/cv2_raster_cases.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn diff(canvas: &Canvas, want: &[u8]) -> usize {
    canvas.data().iter().zip(want).filter(|(a, b)| a != b).count()
}

#[test]
fn thick_polylines_match_opencv_exactly() {
    let c = cases();
    let (w, h) = (
        c["width"].as_u64().unwrap() as usize,
        c["height"].as_u64().unwrap() as usize,
    );
    for (i, case) in c["lines"].as_array().unwrap().iter().enumerate() {
        let mut canvas = Canvas::new(w, h);
        canvas.polyline_thick2(&points(&case["points"]), 1);
        assert_eq!(
            diff(&canvas, &unpack(case["mask"].as_str().unwrap(), w * h)),
            0,
            "line case {i}"
        );
    }
}

#[test]
fn fill_poly_matches_opencv_exactly_inside_the_canvas() {
    let c = cases();
    let (w, h) = (
        c["width"].as_u64().unwrap() as usize,
        c["height"].as_u64().unwrap() as usize,
    );
    for (i, case) in c["polys_inside"].as_array().unwrap().iter().enumerate() {
        let contours: Vec<Vec<[i64; 2]>> = case["contours"].as_array().unwrap().iter().map(points).collect();
        let mut canvas = Canvas::new(w, h);
        canvas.fill_poly(&contours, 1);
        assert_eq!(
            diff(&canvas, &unpack(case["mask"].as_str().unwrap(), w * h)),
            0,
            "poly case {i}"
        );
    }
}

#[test]
fn fill_poly_is_close_to_opencv_when_clipped() {
    // Vertices outside the canvas: OpenCV re-anchors clipped edges in a way we follow only approximately
    // (map polygons are clipped to the patch before filling, so this only matters on the border column/row).
    let c = cases();
    let (w, h) = (
        c["width"].as_u64().unwrap() as usize,
        c["height"].as_u64().unwrap() as usize,
    );
    let (mut wrong, mut exact) = (0, 0);
    let all = c["polys_outside"].as_array().unwrap();
    for case in all {
        let contours: Vec<Vec<[i64; 2]>> = case["contours"].as_array().unwrap().iter().map(points).collect();
        let mut canvas = Canvas::new(w, h);
        canvas.fill_poly(&contours, 1);
        let d = diff(&canvas, &unpack(case["mask"].as_str().unwrap(), w * h));
        wrong += d;
        exact += usize::from(d == 0);
    }
    assert!(
        exact * 10 >= all.len() * 9,
        "only {exact} of {} clipped cases are exact",
        all.len()
    );
    assert!(wrong * 1000 < all.len() * w * h, "{wrong} wrong pixels");
}
