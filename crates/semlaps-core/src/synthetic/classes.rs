//! The NYU40 ids the generator labels its objects with (ScanNet writes NYU40 ids too;
//! the mapping to the 20 benchmark classes lives in the Python package).

pub const WALL: u16 = 1;
pub const FLOOR: u16 = 2;
pub const CABINET: u16 = 3;
pub const BED: u16 = 4;
pub const CHAIR: u16 = 5;
pub const SOFA: u16 = 6;
pub const TABLE: u16 = 7;
pub const DOOR: u16 = 8;
pub const WINDOW: u16 = 9;
pub const BOOKSHELF: u16 = 10;
pub const PICTURE: u16 = 11;
pub const COUNTER: u16 = 12;
pub const DESK: u16 = 14;
pub const CURTAIN: u16 = 16;
pub const CEILING: u16 = 22;
pub const REFRIGERATOR: u16 = 24;
pub const SHOWER_CURTAIN: u16 = 28;
pub const TOILET: u16 = 33;
pub const SINK: u16 = 34;
pub const BATHTUB: u16 = 36;
pub const OTHER_FURNITURE: u16 = 39;

/// NYU40 name of an id the generator uses.
pub fn name(nyu40: u16) -> &'static str {
    match nyu40 {
        WALL => "wall",
        FLOOR => "floor",
        CABINET => "cabinet",
        BED => "bed",
        CHAIR => "chair",
        SOFA => "sofa",
        TABLE => "table",
        DOOR => "door",
        WINDOW => "window",
        BOOKSHELF => "bookshelf",
        PICTURE => "picture",
        COUNTER => "counter",
        DESK => "desk",
        CURTAIN => "curtain",
        CEILING => "ceiling",
        REFRIGERATOR => "refrigerator",
        SHOWER_CURTAIN => "shower curtain",
        TOILET => "toilet",
        SINK => "sink",
        BATHTUB => "bathtub",
        OTHER_FURNITURE => "otherfurniture",
        _ => "unknown",
    }
}
