//! The 80 COCO categories with their Omni3D (COCO3D) category ids.
//!
//! la3d carries its own copy of the ids LabelAny3D's release uses; a test checks it
//! against the shared reference table.

/// One COCO category and its Omni3D id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Category {
    /// COCO's own category id (1 to 90, with gaps).
    pub coco_id: u32,
    pub omni3d_id: u32,
    pub name: &'static str,
    pub supercategory: &'static str,
}

/// COCO3D's `info.id` / `dataset_id` for val and train.
pub const COCO3D_DATASET_ID_VAL: u32 = 22;
pub const COCO3D_DATASET_ID_TRAIN: u32 = 23;
/// First COCO3D image and annotation ids of each split.
pub const COCO3D_IMAGE_ID_START_VAL: u64 = 1000000;
pub const COCO3D_IMAGE_ID_START_TRAIN: u64 = 2000000;
pub const COCO3D_ANNOTATION_ID_START_VAL: u64 = 100000000;
pub const COCO3D_ANNOTATION_ID_START_TRAIN: u64 = 200000000;

/// The ten COCO categories COCO3D's evaluation leaves out (too few instances or extreme
/// aspect ratios).
pub const COCO3D_EXCLUDED: [&str; 10] = [
    "stop sign",
    "baseball bat",
    "baseball glove",
    "knife",
    "spoon",
    "hot dog",
    "toaster",
    "scissors",
    "hair drier",
    "toothbrush",
];

/// In COCO's category order.
pub const CATEGORIES: [Category; 80] = [
    Category {
        coco_id: 1,
        omni3d_id: 7,
        name: "person",
        supercategory: "person",
    },
    Category {
        coco_id: 2,
        omni3d_id: 11,
        name: "bicycle",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 3,
        omni3d_id: 1,
        name: "car",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 4,
        omni3d_id: 10,
        name: "motorcycle",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 5,
        omni3d_id: 98,
        name: "airplane",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 6,
        omni3d_id: 12,
        name: "bus",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 7,
        omni3d_id: 99,
        name: "train",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 8,
        omni3d_id: 5,
        name: "truck",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 9,
        omni3d_id: 100,
        name: "boat",
        supercategory: "vehicle",
    },
    Category {
        coco_id: 10,
        omni3d_id: 101,
        name: "traffic light",
        supercategory: "outdoor",
    },
    Category {
        coco_id: 11,
        omni3d_id: 102,
        name: "fire hydrant",
        supercategory: "outdoor",
    },
    Category {
        coco_id: 13,
        omni3d_id: 103,
        name: "stop sign",
        supercategory: "outdoor",
    },
    Category {
        coco_id: 14,
        omni3d_id: 104,
        name: "parking meter",
        supercategory: "outdoor",
    },
    Category {
        coco_id: 15,
        omni3d_id: 105,
        name: "bench",
        supercategory: "outdoor",
    },
    Category {
        coco_id: 16,
        omni3d_id: 106,
        name: "bird",
        supercategory: "animal",
    },
    Category {
        coco_id: 17,
        omni3d_id: 107,
        name: "cat",
        supercategory: "animal",
    },
    Category {
        coco_id: 18,
        omni3d_id: 108,
        name: "dog",
        supercategory: "animal",
    },
    Category {
        coco_id: 19,
        omni3d_id: 109,
        name: "horse",
        supercategory: "animal",
    },
    Category {
        coco_id: 20,
        omni3d_id: 110,
        name: "sheep",
        supercategory: "animal",
    },
    Category {
        coco_id: 21,
        omni3d_id: 111,
        name: "cow",
        supercategory: "animal",
    },
    Category {
        coco_id: 22,
        omni3d_id: 112,
        name: "elephant",
        supercategory: "animal",
    },
    Category {
        coco_id: 23,
        omni3d_id: 113,
        name: "bear",
        supercategory: "animal",
    },
    Category {
        coco_id: 24,
        omni3d_id: 114,
        name: "zebra",
        supercategory: "animal",
    },
    Category {
        coco_id: 25,
        omni3d_id: 115,
        name: "giraffe",
        supercategory: "animal",
    },
    Category {
        coco_id: 27,
        omni3d_id: 116,
        name: "backpack",
        supercategory: "accessory",
    },
    Category {
        coco_id: 28,
        omni3d_id: 117,
        name: "umbrella",
        supercategory: "accessory",
    },
    Category {
        coco_id: 31,
        omni3d_id: 118,
        name: "handbag",
        supercategory: "accessory",
    },
    Category {
        coco_id: 32,
        omni3d_id: 119,
        name: "tie",
        supercategory: "accessory",
    },
    Category {
        coco_id: 33,
        omni3d_id: 120,
        name: "suitcase",
        supercategory: "accessory",
    },
    Category {
        coco_id: 34,
        omni3d_id: 121,
        name: "frisbee",
        supercategory: "sports",
    },
    Category {
        coco_id: 35,
        omni3d_id: 122,
        name: "skis",
        supercategory: "sports",
    },
    Category {
        coco_id: 36,
        omni3d_id: 123,
        name: "snowboard",
        supercategory: "sports",
    },
    Category {
        coco_id: 37,
        omni3d_id: 124,
        name: "sports ball",
        supercategory: "sports",
    },
    Category {
        coco_id: 38,
        omni3d_id: 125,
        name: "kite",
        supercategory: "sports",
    },
    Category {
        coco_id: 39,
        omni3d_id: 126,
        name: "baseball bat",
        supercategory: "sports",
    },
    Category {
        coco_id: 40,
        omni3d_id: 127,
        name: "baseball glove",
        supercategory: "sports",
    },
    Category {
        coco_id: 41,
        omni3d_id: 128,
        name: "skateboard",
        supercategory: "sports",
    },
    Category {
        coco_id: 42,
        omni3d_id: 129,
        name: "surfboard",
        supercategory: "sports",
    },
    Category {
        coco_id: 43,
        omni3d_id: 130,
        name: "tennis racket",
        supercategory: "sports",
    },
    Category {
        coco_id: 44,
        omni3d_id: 15,
        name: "bottle",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 46,
        omni3d_id: 131,
        name: "wine glass",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 47,
        omni3d_id: 19,
        name: "cup",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 48,
        omni3d_id: 132,
        name: "fork",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 49,
        omni3d_id: 133,
        name: "knife",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 50,
        omni3d_id: 134,
        name: "spoon",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 51,
        omni3d_id: 56,
        name: "bowl",
        supercategory: "kitchen",
    },
    Category {
        coco_id: 52,
        omni3d_id: 135,
        name: "banana",
        supercategory: "food",
    },
    Category {
        coco_id: 53,
        omni3d_id: 136,
        name: "apple",
        supercategory: "food",
    },
    Category {
        coco_id: 54,
        omni3d_id: 137,
        name: "sandwich",
        supercategory: "food",
    },
    Category {
        coco_id: 55,
        omni3d_id: 138,
        name: "orange",
        supercategory: "food",
    },
    Category {
        coco_id: 56,
        omni3d_id: 139,
        name: "broccoli",
        supercategory: "food",
    },
    Category {
        coco_id: 57,
        omni3d_id: 140,
        name: "carrot",
        supercategory: "food",
    },
    Category {
        coco_id: 58,
        omni3d_id: 141,
        name: "hot dog",
        supercategory: "food",
    },
    Category {
        coco_id: 59,
        omni3d_id: 142,
        name: "pizza",
        supercategory: "food",
    },
    Category {
        coco_id: 60,
        omni3d_id: 143,
        name: "donut",
        supercategory: "food",
    },
    Category {
        coco_id: 61,
        omni3d_id: 144,
        name: "cake",
        supercategory: "food",
    },
    Category {
        coco_id: 62,
        omni3d_id: 18,
        name: "chair",
        supercategory: "furniture",
    },
    Category {
        coco_id: 63,
        omni3d_id: 145,
        name: "couch",
        supercategory: "furniture",
    },
    Category {
        coco_id: 64,
        omni3d_id: 73,
        name: "potted plant",
        supercategory: "furniture",
    },
    Category {
        coco_id: 65,
        omni3d_id: 39,
        name: "bed",
        supercategory: "furniture",
    },
    Category {
        coco_id: 67,
        omni3d_id: 146,
        name: "dining table",
        supercategory: "furniture",
    },
    Category {
        coco_id: 70,
        omni3d_id: 32,
        name: "toilet",
        supercategory: "furniture",
    },
    Category {
        coco_id: 72,
        omni3d_id: 147,
        name: "tv",
        supercategory: "electronic",
    },
    Category {
        coco_id: 73,
        omni3d_id: 20,
        name: "laptop",
        supercategory: "electronic",
    },
    Category {
        coco_id: 74,
        omni3d_id: 81,
        name: "mouse",
        supercategory: "electronic",
    },
    Category {
        coco_id: 75,
        omni3d_id: 95,
        name: "remote",
        supercategory: "electronic",
    },
    Category {
        coco_id: 76,
        omni3d_id: 77,
        name: "keyboard",
        supercategory: "electronic",
    },
    Category {
        coco_id: 77,
        omni3d_id: 148,
        name: "cell phone",
        supercategory: "electronic",
    },
    Category {
        coco_id: 78,
        omni3d_id: 54,
        name: "microwave",
        supercategory: "appliance",
    },
    Category {
        coco_id: 79,
        omni3d_id: 57,
        name: "oven",
        supercategory: "appliance",
    },
    Category {
        coco_id: 80,
        omni3d_id: 72,
        name: "toaster",
        supercategory: "appliance",
    },
    Category {
        coco_id: 81,
        omni3d_id: 28,
        name: "sink",
        supercategory: "appliance",
    },
    Category {
        coco_id: 82,
        omni3d_id: 49,
        name: "refrigerator",
        supercategory: "appliance",
    },
    Category {
        coco_id: 84,
        omni3d_id: 149,
        name: "book",
        supercategory: "indoor",
    },
    Category {
        coco_id: 85,
        omni3d_id: 87,
        name: "clock",
        supercategory: "indoor",
    },
    Category {
        coco_id: 86,
        omni3d_id: 58,
        name: "vase",
        supercategory: "indoor",
    },
    Category {
        coco_id: 87,
        omni3d_id: 150,
        name: "scissors",
        supercategory: "indoor",
    },
    Category {
        coco_id: 88,
        omni3d_id: 151,
        name: "teddy bear",
        supercategory: "indoor",
    },
    Category {
        coco_id: 89,
        omni3d_id: 152,
        name: "hair drier",
        supercategory: "indoor",
    },
    Category {
        coco_id: 90,
        omni3d_id: 153,
        name: "toothbrush",
        supercategory: "indoor",
    },
];

/// The category of a COCO name.
pub fn by_name(name: &str) -> Option<&'static Category> {
    CATEGORIES.iter().find(|c| c.name == name)
}

/// The category of a COCO id.
pub fn by_coco_id(id: u32) -> Option<&'static Category> {
    CATEGORIES.iter().find(|c| c.coco_id == id)
}

/// The category of an Omni3D id.
pub fn by_omni3d_id(id: u32) -> Option<&'static Category> {
    CATEGORIES.iter().find(|c| c.omni3d_id == id)
}

/// Whether COCO3D's evaluation includes the category.
pub fn in_coco3d_eval(name: &str) -> bool {
    !COCO3D_EXCLUDED.contains(&name)
}
