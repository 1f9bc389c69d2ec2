//! Size priors for the 80 COCO categories: a typical real-world object of each, `[w, h, l]`
//! in metres in Omni3D's convention (`h` vertical; `l` and `w` horizontal, matched in either order), for the
//! OVM3D-Det baseline. OVM3D-Det's released priors cover SUN RGB-D, KITTI, ARKitScenes and
//! nuScenes only; these were written for la3d from common dimensions of the typical
//! object, each with what it stands for. They are deliberately one number per class: the
//! baseline's known weakness is the classes whose size varies (people of all ages, calves
//! and grown elephants, dinghies and ferries), and the benchmark should show it, not hide it.

/// One category's prior.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SizePrior {
    pub name: &'static str,
    /// `[w, h, l]`, metres.
    pub whl_m: [f64; 3],
    /// What the numbers stand for.
    pub source: &'static str,
    /// Indoor objects get OVM3D-Det's indoor rules (lenient footprint, height floor),
    /// the rest its outdoor rules.
    pub indoor: bool,
}

const fn p(
    name: &'static str,
    w: f64,
    h: f64,
    l: f64,
    indoor: bool,
    source: &'static str,
) -> SizePrior {
    SizePrior {
        name,
        whl_m: [w, h, l],
        source,
        indoor,
    }
}

pub const PRIORS: [SizePrior; 80] = [
    p(
        "person",
        0.45,
        1.70,
        0.30,
        false,
        "standing adult: stature about 1.7 m, shoulder breadth 0.45 m, depth 0.3 m",
    ),
    p(
        "bicycle",
        0.60,
        1.05,
        1.75,
        false,
        "adult city or road bicycle: wheelbase plus wheels about 1.75 m, handlebar width 0.6 m",
    ),
    p(
        "car",
        1.82,
        1.48,
        4.60,
        false,
        "mid-size sedan (e.g. a C/D-segment car)",
    ),
    p(
        "motorcycle",
        0.80,
        1.15,
        2.10,
        false,
        "mid-size road motorcycle",
    ),
    p(
        "airplane",
        34.0,
        11.8,
        37.6,
        false,
        "narrow-body airliner (A320-family size); parked, seen at airports",
    ),
    p(
        "bus",
        2.55,
        3.10,
        12.0,
        false,
        "12 m single-deck city bus (2.55 m is the EU width limit)",
    ),
    p("train", 3.00, 4.00, 25.0, false, "one passenger railcar"),
    p(
        "truck",
        2.50,
        3.20,
        8.00,
        false,
        "medium rigid delivery truck",
    ),
    p(
        "boat",
        2.00,
        1.20,
        5.00,
        false,
        "small motorboat or rowing boat, the most common boats in photos",
    ),
    p(
        "traffic light",
        0.35,
        1.00,
        0.30,
        false,
        "three-aspect signal head",
    ),
    p("fire hydrant", 0.40, 0.75, 0.40, false, "pillar hydrant"),
    p(
        "stop sign",
        0.10,
        0.75,
        0.75,
        false,
        "octagonal sign plate, 750 mm across",
    ),
    p(
        "parking meter",
        0.30,
        1.50,
        0.25,
        false,
        "single-space meter on its post",
    ),
    p("bench", 0.60, 0.85, 1.60, false, "park bench with backrest"),
    p("bird", 0.12, 0.20, 0.25, false, "pigeon-sized bird"),
    p(
        "cat",
        0.20,
        0.30,
        0.50,
        true,
        "adult domestic cat, body without tail",
    ),
    p("dog", 0.30, 0.60, 0.85, false, "medium dog (about 20 kg)"),
    p(
        "horse",
        0.60,
        1.60,
        2.20,
        false,
        "adult riding horse: withers about 1.6 m",
    ),
    p("sheep", 0.45, 0.90, 1.20, false, "adult sheep"),
    p("cow", 0.70, 1.45, 2.40, false, "adult dairy cow"),
    p(
        "elephant",
        1.50,
        2.80,
        4.50,
        false,
        "adult African or Asian elephant (calves are far smaller)",
    ),
    p(
        "bear",
        0.90,
        1.20,
        2.00,
        false,
        "adult brown bear on all fours",
    ),
    p("zebra", 0.50, 1.35, 2.30, false, "adult plains zebra"),
    p(
        "giraffe",
        1.00,
        4.80,
        2.50,
        false,
        "adult giraffe, head height",
    ),
    p(
        "backpack",
        0.30,
        0.45,
        0.20,
        true,
        "day pack of about 25 litres",
    ),
    p("umbrella", 1.00, 0.90, 1.00, false, "open hand umbrella"),
    p("handbag", 0.12, 0.25, 0.32, true, "handbag or shoulder bag"),
    p("tie", 0.02, 0.55, 0.08, true, "necktie as worn"),
    p(
        "suitcase",
        0.25,
        0.65,
        0.45,
        true,
        "medium check-in suitcase standing upright",
    ),
    p(
        "frisbee",
        0.27,
        0.03,
        0.27,
        false,
        "175 g ultimate disc, 27 cm across",
    ),
    p("skis", 0.10, 0.05, 1.70, false, "a pair of adult skis"),
    p("snowboard", 0.25, 0.05, 1.55, false, "adult snowboard"),
    p(
        "sports ball",
        0.22,
        0.22,
        0.22,
        false,
        "size-5 football (22 cm)",
    ),
    p("kite", 0.10, 0.90, 1.00, false, "single-line diamond kite"),
    p(
        "baseball bat",
        0.07,
        0.07,
        0.84,
        false,
        "adult bat of 33 inches",
    ),
    p("baseball glove", 0.10, 0.30, 0.25, false, "fielder's glove"),
    p(
        "skateboard",
        0.21,
        0.11,
        0.80,
        false,
        "standard deck with trucks and wheels",
    ),
    p(
        "surfboard",
        0.55,
        0.08,
        2.10,
        false,
        "short to mid-length surfboard",
    ),
    p(
        "tennis racket",
        0.03,
        0.27,
        0.69,
        false,
        "standard adult racket, 27 inches",
    ),
    p("bottle", 0.07, 0.25, 0.07, true, "wine or 0.75 l bottle"),
    p(
        "wine glass",
        0.08,
        0.20,
        0.08,
        true,
        "standard stemmed wine glass",
    ),
    p("cup", 0.09, 0.10, 0.12, true, "mug with handle"),
    p("fork", 0.03, 0.02, 0.19, true, "table fork"),
    p("knife", 0.02, 0.02, 0.23, true, "table knife"),
    p("spoon", 0.04, 0.02, 0.18, true, "dessert spoon"),
    p("bowl", 0.16, 0.07, 0.16, true, "cereal bowl"),
    p("banana", 0.04, 0.04, 0.19, true, "one banana"),
    p("apple", 0.08, 0.08, 0.08, true, "one apple"),
    p("sandwich", 0.10, 0.05, 0.12, true, "sandwich half"),
    p("orange", 0.08, 0.08, 0.08, true, "one orange"),
    p("broccoli", 0.12, 0.15, 0.12, true, "broccoli head"),
    p("carrot", 0.03, 0.03, 0.18, true, "one carrot"),
    p("hot dog", 0.05, 0.05, 0.18, true, "hot dog in its bun"),
    p("pizza", 0.30, 0.03, 0.30, true, "12-inch pizza"),
    p("donut", 0.09, 0.04, 0.09, true, "ring doughnut"),
    p("cake", 0.22, 0.10, 0.22, true, "round layer cake"),
    p(
        "chair",
        0.50,
        0.88,
        0.50,
        true,
        "dining chair with backrest",
    ),
    p("couch", 0.90, 0.85, 2.00, true, "three-seat sofa"),
    p(
        "potted plant",
        0.35,
        0.60,
        0.35,
        true,
        "house plant in its pot",
    ),
    p(
        "bed",
        1.60,
        0.60,
        2.05,
        true,
        "double bed with mattress (headboard not counted)",
    ),
    p(
        "dining table",
        0.90,
        0.75,
        1.60,
        true,
        "table for six; 0.75 m is the usual height",
    ),
    p(
        "toilet",
        0.38,
        0.78,
        0.68,
        true,
        "close-coupled toilet with cistern",
    ),
    p(
        "tv",
        0.10,
        0.65,
        1.10,
        true,
        "48 to 50 inch flat TV on its stand",
    ),
    p("laptop", 0.24, 0.22, 0.34, true, "14-inch laptop, open"),
    p("mouse", 0.06, 0.04, 0.11, true, "computer mouse"),
    p("remote", 0.05, 0.02, 0.18, true, "TV remote control"),
    p("keyboard", 0.14, 0.03, 0.44, true, "full-size keyboard"),
    p(
        "cell phone",
        0.01,
        0.15,
        0.07,
        true,
        "smartphone held upright",
    ),
    p(
        "microwave",
        0.40,
        0.30,
        0.50,
        true,
        "countertop microwave oven",
    ),
    p(
        "oven",
        0.60,
        0.85,
        0.60,
        true,
        "free-standing cooker (60 cm standard width)",
    ),
    p("toaster", 0.18, 0.20, 0.28, true, "two-slot toaster"),
    p("sink", 0.45, 0.20, 0.60, true, "kitchen or bathroom basin"),
    p(
        "refrigerator",
        0.65,
        1.80,
        0.70,
        true,
        "fridge-freezer, 60-70 cm standard width",
    ),
    p(
        "book",
        0.16,
        0.24,
        0.03,
        true,
        "hardback standing on a shelf",
    ),
    p("clock", 0.05, 0.30, 0.30, true, "wall clock"),
    p("vase", 0.15, 0.30, 0.15, true, "flower vase"),
    p("scissors", 0.01, 0.08, 0.20, true, "household scissors"),
    p(
        "teddy bear",
        0.20,
        0.35,
        0.25,
        true,
        "medium teddy bear, sitting",
    ),
    p("hair drier", 0.08, 0.22, 0.25, true, "hand-held hair dryer"),
    p("toothbrush", 0.02, 0.02, 0.19, true, "manual toothbrush"),
];

pub fn prior(name: &str) -> Option<&'static SizePrior> {
    PRIORS.iter().find(|p| p.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_coco_category_has_one_prior_with_a_source() {
        for c in la3d_formats::categories::CATEGORIES.iter() {
            let p = prior(c.name).unwrap_or_else(|| panic!("no prior for {}", c.name));
            assert!(p.whl_m.iter().all(|v| *v > 0.0 && *v < 100.0), "{p:?}");
            assert!(p.source.len() > 8, "{}", p.name);
        }
        let names: std::collections::BTreeSet<_> = PRIORS.iter().map(|p| p.name).collect();
        assert_eq!(names.len(), 80);
    }
}
