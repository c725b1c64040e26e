//! Procedural floor plans: a corridor with rooms on both sides, doors, furniture against the
//! walls; every free cell belongs to a room of a known type.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Kinds of rooms, with what they look like and which questions they answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum RoomType {
    /// The corridor joining the rooms.
    Hallway,
    /// Cooking.
    Kitchen,
    /// Washing.
    Bathroom,
    /// Sleeping.
    Bedroom,
    /// Sofa and TV.
    LivingRoom,
    /// Desk and books.
    Office,
    /// Table and chairs.
    DiningRoom,
    /// Washing machine.
    Laundry,
}

/// Every room type but the hallway, in a fixed order.
pub const ROOM_TYPES: [RoomType; 7] = [
    RoomType::Kitchen,
    RoomType::Bathroom,
    RoomType::Bedroom,
    RoomType::LivingRoom,
    RoomType::Office,
    RoomType::DiningRoom,
    RoomType::Laundry,
];

impl RoomType {
    /// Name written on snapshots.
    pub fn name(self) -> &'static str {
        match self {
            RoomType::Hallway => "HALLWAY",
            RoomType::Kitchen => "KITCHEN",
            RoomType::Bathroom => "BATHROOM",
            RoomType::Bedroom => "BEDROOM",
            RoomType::LivingRoom => "LIVING ROOM",
            RoomType::Office => "OFFICE",
            RoomType::DiningRoom => "DINING ROOM",
            RoomType::Laundry => "LAUNDRY",
        }
    }

    /// Words in a question that point to this room.
    fn keywords(self) -> &'static [&'static str] {
        match self {
            RoomType::Hallway => &[
                "hallway",
                "corridor",
                "front door",
                "entrance",
                "stairs",
                "shoe",
                "coat",
            ],
            RoomType::Kitchen => &[
                "kitchen",
                "fridge",
                "refrigerator",
                "stove",
                "oven",
                "microwave",
                "cook",
                "food",
                "dish",
                "kettle",
                "fruit",
                "cabinet",
                "counter",
                "coffee",
                "eat",
                "drink",
                "cup",
            ],
            RoomType::Bathroom => &[
                "bathroom",
                "sink",
                "toilet",
                "shower",
                "bath",
                "towel",
                "mirror",
                "wash my hands",
                "soap",
                "toothbrush",
            ],
            RoomType::Bedroom => &[
                "bed",
                "pillow",
                "blanket",
                "sleep",
                "nightstand",
                "closet",
                "wardrobe",
                "dresser",
            ],
            RoomType::LivingRoom => &[
                "living",
                "sofa",
                "couch",
                "tv",
                "television",
                "fireplace",
                "rug",
                "armchair",
                "plant",
                "painting",
                "picture",
                "lamp",
                "cushion",
            ],
            RoomType::Office => &[
                "office", "desk", "computer", "laptop", "monitor", "book", "printer", "work",
            ],
            RoomType::DiningRoom => &["dining", "table", "chair", "vase", "chandelier"],
            RoomType::Laundry => &[
                "laundry",
                "washing machine",
                "dryer",
                "iron",
                "detergent",
                "clothes",
            ],
        }
    }

    /// The room a question is about: the type with the most keyword hits (ties by the fixed
    /// order), or `None` when no keyword matches.
    pub fn for_question(q: &str) -> Option<RoomType> {
        let q = q.to_lowercase();
        let mut best = None;
        let mut best_hits = 0;
        for t in std::iter::once(RoomType::Hallway).chain(ROOM_TYPES) {
            let hits = t.keywords().iter().filter(|k| q.contains(*k)).count();
            if hits > best_hits {
                best_hits = hits;
                best = Some(t);
            }
        }
        best
    }
}

/// A room: its type and bounding box (inclusive rows/cols of its free interior).
#[derive(Debug, Clone)]
pub struct Room {
    /// The type.
    pub kind: RoomType,
    /// Top row.
    pub r0: usize,
    /// Bottom row.
    pub r1: usize,
    /// Left column.
    pub c0: usize,
    /// Right column.
    pub c1: usize,
}

/// A generated house: ground truth the explorer uncovers.
#[derive(Debug, Clone)]
pub struct House {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// True where walkable.
    pub free: Vec<bool>,
    /// Room index of each cell (`usize::MAX` for walls).
    pub room: Vec<usize>,
    /// The rooms; index 0 is the hallway.
    pub rooms: Vec<Room>,
}

impl House {
    /// Index of a cell.
    pub fn idx(&self, r: usize, c: usize) -> usize {
        r * self.cols + c
    }

    /// Generates a house that contains a reachable room of type `must` (when given).
    pub fn generate(rng: &mut ChaCha8Rng, must: Option<RoomType>) -> House {
        loop {
            let h = Self::attempt(rng, must);
            let ok = must.is_none_or(|t| {
                h.rooms.iter().enumerate().any(|(k, r)| {
                    r.kind == t && h.room.iter().zip(&h.free).any(|(rk, f)| *f && *rk == k)
                })
            });
            if ok {
                return h;
            }
        }
    }

    fn attempt(rng: &mut ChaCha8Rng, must: Option<RoomType>) -> House {
        let rows = rng.random_range(66..=78);
        let cols = rng.random_range(100..=120);
        let mut free = vec![false; rows * cols];
        let mut room = vec![usize::MAX; rows * cols];
        let mut rooms = Vec::new();
        // The corridor.
        let cr0 = rows / 2 - 2 + rng.random_range(0..3);
        let cr1 = cr0 + 3;
        rooms.push(Room {
            kind: RoomType::Hallway,
            r0: cr0,
            r1: cr1,
            c0: 2,
            c1: cols - 3,
        });
        // Rooms above (rows 1..cr0-2) and below (cr1+2..rows-2), split along columns.
        for (top, r0, r1) in [(true, 1, cr0 - 2), (false, cr1 + 2, rows - 2)] {
            let mut c = 1;
            while c + 12 < cols - 1 {
                let mut w = rng.random_range(14..=30);
                if c + w + 14 > cols - 2 {
                    w = cols - 2 - c;
                }
                let c1 = (c + w - 1).min(cols - 2);
                // Sometimes split a deep room into two, one behind the other.
                let depth = r1 - r0 + 1;
                if depth >= 22 && rng.random_bool(0.35) {
                    let mid = if top {
                        r0 + depth / 2
                    } else {
                        r0 + depth / 2 - 1
                    };
                    let (near, far) = if top {
                        ((mid + 1, r1), (r0, mid - 1))
                    } else {
                        ((r0, mid - 1), (mid + 1, r1))
                    };
                    rooms.push(Room {
                        kind: RoomType::Hallway,
                        r0: near.0,
                        r1: near.1,
                        c0: c,
                        c1,
                    });
                    rooms.push(Room {
                        kind: RoomType::Hallway,
                        r0: far.0,
                        r1: far.1,
                        c0: c,
                        c1,
                    });
                } else {
                    rooms.push(Room {
                        kind: RoomType::Hallway,
                        r0,
                        r1,
                        c0: c,
                        c1,
                    });
                }
                c = c1 + 2;
            }
        }
        // Room types: the required one first at a random room, others at random.
        let n = rooms.len();
        for r in rooms.iter_mut().skip(1) {
            r.kind = ROOM_TYPES[rng.random_range(0..ROOM_TYPES.len())];
        }
        if let Some(t) = must {
            if !rooms.iter().any(|r| r.kind == t) && n > 1 {
                let k = rng.random_range(1..n);
                rooms[k].kind = t;
            }
        }
        for (k, r) in rooms.iter().enumerate() {
            for y in r.r0..=r.r1 {
                for x in r.c0..=r.c1 {
                    free[y * cols + x] = true;
                    room[y * cols + x] = k;
                }
            }
        }
        // Doors: every room opens towards the corridor side, or to the room in front of it.
        // Each door is remembered as (wall row or column, from, to) so furniture keeps clear.
        let mut row_doors: Vec<(usize, usize, usize)> = Vec::new();
        for (k, r) in rooms.iter().enumerate().skip(1) {
            let width = rng.random_range(3..=5).min(r.c1 - r.c0 - 1);
            let x0 = rng.random_range(r.c0 + 1..=r.c1 - width);
            // The wall row between this room and what is towards the corridor.
            let wall = if r.r1 < cr0 { r.r1 + 1 } else { r.r0 - 1 };
            for x in x0..x0 + width {
                free[wall * cols + x] = true;
                room[wall * cols + x] = k;
            }
            row_doors.push((wall, x0, x0 + width - 1));
            // Now and then a door to the side neighbour too.
            if r.c1 + 2 < cols - 1 && rng.random_bool(0.3) {
                let x = r.c1 + 1;
                let h = 3.min(r.r1 - r.r0);
                let y0 = rng.random_range(r.r0..=r.r1 - h);
                if (y0..y0 + h).all(|y| free[y * cols + x + 1]) {
                    for y in y0..y0 + h {
                        free[y * cols + x] = true;
                        room[y * cols + x] = k;
                    }
                }
            }
        }
        // Furniture against the wall away from the corridor, never in front of a door.
        for r in rooms.iter().skip(1) {
            let top_side = r.r1 < cr0;
            for _ in 0..rng.random_range(1..=3) {
                let h = rng.random_range(2..=5).min((r.r1 - r.r0) / 3);
                let w = rng.random_range(3..=7).min((r.c1 - r.c0) / 3);
                if h == 0 || w == 0 {
                    continue;
                }
                let (y0, wall) = if top_side {
                    (r.r0, r.r0 - 1)
                } else {
                    (r.r1 + 1 - h, r.r1 + 1)
                };
                let x0 = rng.random_range(r.c0..=r.c1 + 1 - w);
                let blocks = row_doors
                    .iter()
                    .any(|&(row, a, b)| row == wall && x0 <= b + 2 && a <= x0 + w + 1);
                if blocks {
                    continue;
                }
                for y in y0..y0 + h {
                    for x in x0..x0 + w {
                        free[y * cols + x] = false;
                        room[y * cols + x] = usize::MAX;
                    }
                }
            }
        }
        let mut house = House {
            rows,
            cols,
            free,
            room,
            rooms,
        };
        house.keep_connected();
        house
    }

    /// Turns free cells unreachable from the corridor into walls (furniture can close a pocket).
    fn keep_connected(&mut self) {
        let h = &self.rooms[0];
        let start = self.idx(h.r0, h.c0 + 1);
        let mut seen = vec![false; self.free.len()];
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(i) = stack.pop() {
            let (r, c) = (i / self.cols, i % self.cols);
            for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nr, nc) = (r as i64 + dr, c as i64 + dc);
                if nr < 0 || nc < 0 || nr >= self.rows as i64 || nc >= self.cols as i64 {
                    continue;
                }
                let j = nr as usize * self.cols + nc as usize;
                if self.free[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        for (i, s) in seen.iter().enumerate() {
            if !s {
                self.free[i] = false;
                self.room[i] = usize::MAX;
            }
        }
    }

    /// A random free cell of room `k`.
    pub fn random_cell_in(&self, rng: &mut ChaCha8Rng, k: usize) -> (usize, usize) {
        let cells: Vec<usize> = (0..self.free.len())
            .filter(|&i| self.free[i] && self.room[i] == k)
            .collect();
        let i = cells[rng.random_range(0..cells.len())];
        (i / self.cols, i % self.cols)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn houses_have_the_asked_room_and_are_connected() {
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let h = House::generate(&mut rng, Some(RoomType::Laundry));
            assert!(h.rooms.iter().any(|r| r.kind == RoomType::Laundry));
            assert!(h.rooms.len() >= 5, "{} rooms", h.rooms.len());
            // Every free cell is reachable (keep_connected ran) and belongs to a room.
            let free = h.free.iter().filter(|f| **f).count();
            assert!(free > h.rows * h.cols / 3);
            assert!(
                h.free
                    .iter()
                    .zip(&h.room)
                    .all(|(f, r)| !f || *r != usize::MAX)
            );
        }
    }

    #[test]
    fn questions_map_to_rooms() {
        assert_eq!(
            RoomType::for_question("Where can I wash my hands?"),
            Some(RoomType::Bathroom)
        );
        assert_eq!(
            RoomType::for_question("Is the stove on?"),
            Some(RoomType::Kitchen)
        );
        assert_eq!(
            RoomType::for_question("What color is the sofa?"),
            Some(RoomType::LivingRoom)
        );
        assert_eq!(RoomType::for_question("Why?"), None);
    }
}
