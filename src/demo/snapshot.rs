//! Frontier snapshots drawn procedurally: the room that lies beyond the frontier, in its
//! colours, with its typical objects, and a label strip naming the room and what is in it.

use super::house::RoomType;
use crate::images::font;
use image::{Rgb, RgbImage};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Objects the drawer knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Obj {
    Fridge,
    Stove,
    Counter,
    Sink,
    Toilet,
    Bathtub,
    Mirror,
    Bed,
    Wardrobe,
    Nightstand,
    Sofa,
    Tv,
    Plant,
    Painting,
    Desk,
    Bookshelf,
    Chair,
    Table,
    Washer,
    Dryer,
    Door,
    Shoes,
}

impl Obj {
    fn name(self) -> &'static str {
        match self {
            Obj::Fridge => "FRIDGE",
            Obj::Stove => "STOVE",
            Obj::Counter => "COUNTER",
            Obj::Sink => "SINK",
            Obj::Toilet => "TOILET",
            Obj::Bathtub => "BATHTUB",
            Obj::Mirror => "MIRROR",
            Obj::Bed => "BED",
            Obj::Wardrobe => "WARDROBE",
            Obj::Nightstand => "NIGHTSTAND",
            Obj::Sofa => "SOFA",
            Obj::Tv => "TV",
            Obj::Plant => "PLANT",
            Obj::Painting => "PAINTING",
            Obj::Desk => "DESK",
            Obj::Bookshelf => "BOOKSHELF",
            Obj::Chair => "CHAIR",
            Obj::Table => "TABLE",
            Obj::Washer => "WASHER",
            Obj::Dryer => "DRYER",
            Obj::Door => "DOOR",
            Obj::Shoes => "SHOES",
        }
    }
}

fn palette(t: RoomType) -> (Rgb<u8>, Rgb<u8>, &'static [Obj]) {
    use Obj::*;
    match t {
        RoomType::Hallway => (
            Rgb([226, 221, 208]),
            Rgb([150, 120, 90]),
            &[Door, Shoes, Painting, Plant],
        ),
        RoomType::Kitchen => (
            Rgb([240, 232, 200]),
            Rgb([190, 190, 185]),
            &[Fridge, Stove, Counter, Sink],
        ),
        RoomType::Bathroom => (
            Rgb([200, 228, 240]),
            Rgb([235, 235, 235]),
            &[Sink, Toilet, Bathtub, Mirror],
        ),
        RoomType::Bedroom => (
            Rgb([225, 210, 235]),
            Rgb([160, 125, 95]),
            &[Bed, Wardrobe, Nightstand, Painting],
        ),
        RoomType::LivingRoom => (
            Rgb([236, 220, 190]),
            Rgb([140, 100, 70]),
            &[Sofa, Tv, Plant, Painting],
        ),
        RoomType::Office => (
            Rgb([210, 225, 210]),
            Rgb([120, 110, 100]),
            &[Desk, Bookshelf, Chair, Plant],
        ),
        RoomType::DiningRoom => (
            Rgb([245, 215, 200]),
            Rgb([130, 95, 70]),
            &[Table, Chair, Painting, Plant],
        ),
        RoomType::Laundry => (
            Rgb([215, 235, 235]),
            Rgb([170, 175, 180]),
            &[Washer, Dryer, Counter, Sink],
        ),
    }
}

fn shade(c: Rgb<u8>, f: f32) -> Rgb<u8> {
    Rgb(c.0.map(|v| (v as f32 * f).clamp(0.0, 255.0) as u8))
}

fn rect(img: &mut RgbImage, x0: i64, y0: i64, w: i64, h: i64, c: Rgb<u8>) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..(y0 + h).min(ih) {
        for x in x0.max(0)..(x0 + w).min(iw) {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

fn ellipse(img: &mut RgbImage, cx: i64, cy: i64, rx: i64, ry: i64, c: Rgb<u8>) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for y in (cy - ry).max(0)..(cy + ry + 1).min(ih) {
        for x in (cx - rx).max(0)..(cx + rx + 1).min(iw) {
            let (dx, dy) = (
                (x - cx) as f64 / rx.max(1) as f64,
                (y - cy) as f64 / ry.max(1) as f64,
            );
            if dx * dx + dy * dy <= 1.0 {
                img.put_pixel(x as u32, y as u32, c);
            }
        }
    }
}

/// Draws one object standing on the floor line `base` at horizontal centre `x`, `u` pixels per
/// unit of size.
fn draw_obj(img: &mut RgbImage, o: Obj, x: i64, base: i64, u: i64, rng: &mut ChaCha8Rng) {
    let white = Rgb([245, 245, 245]);
    let dark = Rgb([40, 40, 45]);
    let wood = Rgb([150, 100, 60]);
    let tint = |rng: &mut ChaCha8Rng, c: [u8; 3]| {
        let f = rng.random_range(0.8..1.15);
        shade(Rgb(c), f)
    };
    match o {
        Obj::Fridge => {
            rect(
                img,
                x - 5 * u,
                base - 30 * u,
                10 * u,
                30 * u,
                tint(rng, [225, 228, 232]),
            );
            rect(img, x - 5 * u, base - 20 * u, 10 * u, u / 2 + 1, dark);
            rect(img, x + 3 * u, base - 27 * u, u, 5 * u, dark);
        }
        Obj::Stove => {
            rect(
                img,
                x - 6 * u,
                base - 13 * u,
                12 * u,
                13 * u,
                tint(rng, [60, 60, 65]),
            );
            for k in [-3, 3] {
                ellipse(img, x + k * u, base - 14 * u, 2 * u, u, Rgb([200, 60, 30]));
            }
            rect(img, x - 4 * u, base - 9 * u, 8 * u, 6 * u, dark);
        }
        Obj::Counter => {
            rect(
                img,
                x - 12 * u,
                base - 13 * u,
                24 * u,
                13 * u,
                tint(rng, [180, 140, 100]),
            );
            rect(
                img,
                x - 13 * u,
                base - 14 * u,
                26 * u,
                2 * u,
                tint(rng, [90, 90, 95]),
            );
        }
        Obj::Sink => {
            rect(
                img,
                x - 7 * u,
                base - 12 * u,
                14 * u,
                12 * u,
                tint(rng, [200, 200, 205]),
            );
            ellipse(img, x, base - 13 * u, 6 * u, 2 * u, white);
            rect(
                img,
                x - u / 2,
                base - 18 * u,
                u.max(2),
                5 * u,
                Rgb([160, 160, 170]),
            );
        }
        Obj::Toilet => {
            rect(img, x - 4 * u, base - 18 * u, 8 * u, 7 * u, white);
            ellipse(img, x, base - 7 * u, 5 * u, 4 * u, white);
            rect(img, x - 2 * u, base - 5 * u, 4 * u, 5 * u, white);
        }
        Obj::Bathtub => {
            rect(img, x - 16 * u, base - 10 * u, 32 * u, 10 * u, white);
            rect(
                img,
                x - 14 * u,
                base - 9 * u,
                28 * u,
                3 * u,
                Rgb([150, 200, 230]),
            );
        }
        Obj::Mirror => {
            ellipse(img, x, base - 34 * u, 6 * u, 8 * u, Rgb([180, 210, 225]));
        }
        Obj::Bed => {
            rect(
                img,
                x - 18 * u,
                base - 10 * u,
                36 * u,
                10 * u,
                tint(rng, [120, 90, 160]),
            );
            rect(img, x - 18 * u, base - 18 * u, 4 * u, 18 * u, wood);
            rect(img, x - 13 * u, base - 13 * u, 8 * u, 4 * u, white);
        }
        Obj::Wardrobe => {
            rect(
                img,
                x - 8 * u,
                base - 34 * u,
                16 * u,
                34 * u,
                tint(rng, [140, 95, 60]),
            );
            rect(img, x - u / 4, base - 34 * u, (u / 2).max(1), 34 * u, dark);
        }
        Obj::Nightstand => {
            rect(img, x - 4 * u, base - 8 * u, 8 * u, 8 * u, wood);
            ellipse(img, x, base - 12 * u, 2 * u, 3 * u, Rgb([250, 230, 150]));
        }
        Obj::Sofa => {
            let c = tint(rng, [70, 110, 160]);
            rect(img, x - 18 * u, base - 8 * u, 36 * u, 8 * u, c);
            rect(img, x - 18 * u, base - 14 * u, 36 * u, 6 * u, shade(c, 0.8));
            rect(img, x - 20 * u, base - 11 * u, 3 * u, 11 * u, shade(c, 0.7));
            rect(img, x + 17 * u, base - 11 * u, 3 * u, 11 * u, shade(c, 0.7));
        }
        Obj::Tv => {
            rect(img, x - 11 * u, base - 30 * u, 22 * u, 13 * u, dark);
            rect(
                img,
                x - 10 * u,
                base - 29 * u,
                20 * u,
                11 * u,
                Rgb([40, 70, 110]),
            );
            rect(img, x - 6 * u, base - 8 * u, 12 * u, 8 * u, wood);
        }
        Obj::Plant => {
            rect(
                img,
                x - 3 * u,
                base - 6 * u,
                6 * u,
                6 * u,
                Rgb([170, 90, 50]),
            );
            ellipse(
                img,
                x,
                base - 12 * u,
                6 * u,
                7 * u,
                tint(rng, [50, 140, 60]),
            );
        }
        Obj::Painting => {
            rect(img, x - 8 * u, base - 40 * u, 16 * u, 11 * u, wood);
            rect(
                img,
                x - 7 * u,
                base - 39 * u,
                14 * u,
                9 * u,
                tint(rng, [90, 150, 200]),
            );
            ellipse(
                img,
                x + 2 * u,
                base - 35 * u,
                3 * u,
                2 * u,
                Rgb([240, 200, 60]),
            );
        }
        Obj::Desk => {
            rect(img, x - 12 * u, base - 13 * u, 24 * u, 2 * u, wood);
            rect(img, x - 11 * u, base - 11 * u, 2 * u, 11 * u, wood);
            rect(img, x + 9 * u, base - 11 * u, 2 * u, 11 * u, wood);
            rect(img, x - 5 * u, base - 22 * u, 10 * u, 8 * u, dark);
        }
        Obj::Bookshelf => {
            rect(img, x - 8 * u, base - 32 * u, 16 * u, 32 * u, wood);
            for k in 0..4 {
                let y = base - 30 * u + k * 8 * u;
                let mut bx = x - 7 * u;
                while bx < x + 6 * u {
                    let bw = rng.random_range(1..=2) * u;
                    let c = Rgb([rng.random(), rng.random(), rng.random()]);
                    rect(img, bx, y, bw, 6 * u, c);
                    bx += bw + u / 2;
                }
            }
        }
        Obj::Chair => {
            let c = tint(rng, [120, 80, 50]);
            rect(img, x - 4 * u, base - 9 * u, 8 * u, 2 * u, c);
            rect(img, x - 4 * u, base - 18 * u, 2 * u, 18 * u, c);
            rect(img, x + 2 * u, base - 8 * u, 2 * u, 8 * u, c);
        }
        Obj::Table => {
            rect(img, x - 16 * u, base - 12 * u, 32 * u, 3 * u, wood);
            rect(img, x - 14 * u, base - 10 * u, 2 * u, 10 * u, wood);
            rect(img, x + 12 * u, base - 10 * u, 2 * u, 10 * u, wood);
            ellipse(img, x, base - 15 * u, 2 * u, 3 * u, Rgb([80, 120, 200]));
        }
        Obj::Washer | Obj::Dryer => {
            rect(img, x - 6 * u, base - 14 * u, 12 * u, 14 * u, white);
            ellipse(img, x, base - 7 * u, 4 * u, 4 * u, Rgb([120, 130, 140]));
            ellipse(
                img,
                x,
                base - 7 * u,
                3 * u,
                3 * u,
                if o == Obj::Washer {
                    Rgb([120, 180, 220])
                } else {
                    dark
                },
            );
        }
        Obj::Door => {
            rect(
                img,
                x - 7 * u,
                base - 32 * u,
                14 * u,
                32 * u,
                tint(rng, [120, 80, 50]),
            );
            ellipse(img, x + 4 * u, base - 16 * u, u, u, Rgb([220, 190, 60]));
        }
        Obj::Shoes => {
            ellipse(img, x - 3 * u, base - u, 3 * u, u, dark);
            ellipse(img, x + 3 * u, base - u, 3 * u, u, dark);
        }
    }
}

/// Draws the view through a frontier into a room of type `kind` (`width` × `height`).
pub fn draw(kind: RoomType, width: u32, height: u32, rng: &mut ChaCha8Rng) -> RgbImage {
    let (wall, floor, objs) = palette(kind);
    let (w, h) = (width as i64, height as i64);
    let strip = (h / 10).max(16);
    let view_h = h - strip;
    let horizon = view_h * 11 / 20;
    let mut img = RgbImage::new(width, height);
    // Back wall with a soft vertical gradient, floor in perspective, darker side walls.
    for y in 0..view_h {
        for x in 0..w {
            let c = if y < horizon {
                shade(wall, 0.92 + 0.08 * (y as f32 / horizon as f32))
            } else {
                let t = (y - horizon) as f32 / (view_h - horizon) as f32;
                // Side walls: left/right triangles widening towards the viewer.
                let side = (t * w as f32 * 0.18) as i64;
                if x < side || x >= w - side {
                    shade(wall, 0.75)
                } else {
                    shade(floor, 0.85 + 0.15 * t)
                }
            };
            img.put_pixel(x as u32, y as u32, c);
        }
    }
    // Skirting line.
    rect(&mut img, 0, horizon - 2, w, 3, shade(wall, 0.6));
    // Objects: 2–4 of the room's, spread across the view.
    let u = (w / 80).max(1);
    let n = rng.random_range(2..=4usize).min(objs.len());
    let mut chosen: Vec<Obj> = objs.to_vec();
    for i in (1..chosen.len()).rev() {
        let j = rng.random_range(0..=i);
        chosen.swap(i, j);
    }
    chosen.truncate(n);
    for (k, o) in chosen.iter().enumerate() {
        let slot = w / (n as i64 + 1);
        let x = slot * (k as i64 + 1) + rng.random_range(-(slot / 5)..=slot / 5);
        let base = horizon + rng.random_range(view_h / 20..=view_h / 6);
        draw_obj(&mut img, *o, x, base, u, rng);
    }
    // Label strip: room and objects.
    rect(&mut img, 0, view_h, w, strip, Rgb([30, 33, 40]));
    let mut label = kind.name().to_string();
    for o in &chosen {
        label.push(' ');
        label.push_str(o.name());
    }
    let scale = ((strip - 4) / font::GLYPH_H as i64).clamp(1, 3) as u32;
    while font::text_width(&label, scale) as i64 > w - 8 && label.contains(' ') {
        let cut = label.rfind(' ').unwrap_or(label.len());
        label.truncate(cut);
    }
    let ty = view_h + (strip - font::text_height(scale) as i64) / 2;
    font::draw_text(&mut img, 6, ty, &label, scale, Rgb([250, 250, 250]));
    img
}
