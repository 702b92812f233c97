//! Pictures of what localisation found, drawn over the AIF image: lines
//! coloured by their LTPM type (type 0, bright to dark: orange; type 1, dark
//! to bright: cyan), tips as green crosses, circles in magenta with their
//! centre.

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_cross_mut, draw_hollow_circle_mut, draw_line_segment_mut};

use super::ltpm::FingerLine;
use super::{SphereFound, Tip};
use crate::frame::Frame;
use crate::vision;

pub const TYPE0: Rgb<u8> = Rgb([255, 140, 0]);
pub const TYPE1: Rgb<u8> = Rgb([0, 220, 255]);
pub const TIP: Rgb<u8> = Rgb([40, 255, 40]);
pub const CIRCLE: Rgb<u8> = Rgb([255, 0, 255]);

/// The AIF image as RGB, to draw on.
pub fn base(aif: &Frame) -> RgbImage {
    image::DynamicImage::ImageLuma8(vision::to_gray8(aif)).to_rgb8()
}

/// Draws typed lines (one pixel wide, twice for visibility).
pub fn draw_lines(img: &mut RgbImage, lines: &[FingerLine]) {
    for l in lines {
        let c = if l.line_type == 0 { TYPE0 } else { TYPE1 };
        let (a, b) = (
            (l.top[0] as f32, l.top[1] as f32),
            (l.bottom[0] as f32, l.bottom[1] as f32),
        );
        draw_line_segment_mut(img, a, b, c);
        draw_line_segment_mut(img, (a.0 + 1.0, a.1), (b.0 + 1.0, b.1), c);
    }
}

/// Draws tips as crosses with a small ring.
pub fn draw_tips(img: &mut RgbImage, tips: &[Tip]) {
    for t in tips {
        let (x, y) = (t.tip_px[0].round() as i32, t.tip_px[1].round() as i32);
        draw_cross_mut(img, TIP, x, y);
        draw_hollow_circle_mut(img, (x, y), 6, TIP);
    }
}

/// Draws circles and their centres.
pub fn draw_spheres(img: &mut RgbImage, spheres: &[SphereFound]) {
    for s in spheres {
        let (x, y) = (s.center_px[0].round() as i32, s.center_px[1].round() as i32);
        let r = s.radius_px.round().max(1.0) as i32;
        draw_hollow_circle_mut(img, (x, y), r, CIRCLE);
        draw_hollow_circle_mut(img, (x, y), r + 1, CIRCLE);
        draw_cross_mut(img, CIRCLE, x, y);
    }
}
