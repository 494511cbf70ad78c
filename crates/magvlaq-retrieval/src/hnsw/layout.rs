//! A structural check of a serialised usearch graph before usearch reads it.
//!
//! usearch's loader trusts the graph's links: a neighbour slot beyond the node count or a
//! neighbour list longer than its capacity makes the first search read out of bounds (a
//! segmentation fault in `serve` at start-up, found by fuzzing an index whose graph file
//! was edited and its checksum recomputed). This walks the whole layout of a dense index
//! saved by `Index::save_to_buffer` (usearch 2.x) and refuses anything the loader or a
//! search could trip on:
//!
//! ```text
//! u32 rows, u32 bytes per vector      the matrix
//! rows x bytes per vector             the vectors
//! 64 bytes                            the dense header ("usearch", versions, kinds, counts)
//! u64 size, connectivity, connectivity_base, max_level, entry_slot
//! i16 level per node
//! per node: u64 key, i16 level, then for each level 0..=level:
//!     u32 count, then connectivity_base (level 0) or connectivity slots of u32
//! ```

/// Bytes of the dense header.
const DENSE_HEADER_BYTES: usize = 64;
/// The magic the dense header starts with.
const MAGIC: &[u8] = b"usearch";
/// Bytes of a neighbour slot (`compressed_slot_t`, u32 in the dense index).
const SLOT_BYTES: usize = 4;
/// Bytes of a node's key.
const KEY_BYTES: usize = 8;
/// Highest level a graph of any size reaches (levels grow with log(n) / log(connectivity)).
const MAX_LEVEL: u64 = 64;
/// Largest connectivity accepted (usearch's default is 16; magvlaq's 32).
const MAX_CONNECTIVITY: u64 = 4096;

/// A little-endian reader that reports where the bytes ran out.
struct Cursor<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| format!("the bytes end inside {what} (offset {})", self.at))?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u16(&mut self, what: &str) -> Result<u16, String> {
        let b = self.take(2, what)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(8, what)?;
        Ok(u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
    }
}

/// Checks the layout of `bytes` for a graph of `count` vectors of `vector_bytes` each;
/// `Err` says what is wrong and where.
pub(crate) fn check_layout(bytes: &[u8], count: usize, vector_bytes: usize) -> Result<(), String> {
    let mut c = Cursor { bytes, at: 0 };
    let rows = c.u32("the matrix size")? as usize;
    let row_bytes = c.u32("the matrix size")? as usize;
    if rows != count || row_bytes != vector_bytes {
        return Err(format!("matrix of {rows} x {row_bytes} bytes, expected {count} x {vector_bytes}"));
    }
    let matrix = rows.checked_mul(row_bytes).ok_or("the matrix size overflows")?;
    c.take(matrix, "the vectors")?;
    let head = c.take(DENSE_HEADER_BYTES, "the dense header")?;
    if !head.starts_with(MAGIC) {
        return Err("no usearch magic in the dense header".into());
    }
    let size = c.u64("the graph header")?;
    let connectivity = c.u64("the graph header")?;
    let connectivity_base = c.u64("the graph header")?;
    let max_level = c.u64("the graph header")?;
    let entry_slot = c.u64("the graph header")?;
    if size != count as u64 {
        return Err(format!("graph of {size} nodes, {count} vectors"));
    }
    if !(2..=MAX_CONNECTIVITY).contains(&connectivity)
        || !(connectivity..=2 * MAX_CONNECTIVITY).contains(&connectivity_base)
    {
        return Err(format!("connectivity {connectivity} / base {connectivity_base} out of range"));
    }
    if max_level > MAX_LEVEL {
        return Err(format!("max level {max_level} (at most {MAX_LEVEL})"));
    }
    if count == 0 {
        return if c.at == bytes.len() { Ok(()) } else { Err("bytes after an empty graph".into()) };
    }
    if entry_slot >= size {
        return Err(format!("entry slot {entry_slot} of {size} nodes"));
    }
    let mut levels = Vec::with_capacity(count);
    for i in 0..count {
        let level = c.u16("the node levels")? as i16;
        if level < 0 || level as u64 > max_level {
            return Err(format!("node {i}: level {level} outside 0..={max_level}"));
        }
        levels.push(level as usize);
    }
    if (levels[entry_slot as usize] as u64) < max_level {
        return Err(format!("entry node {entry_slot} is below the max level {max_level}"));
    }
    let (cap0, cap) = (connectivity_base as usize, connectivity as usize);
    for (i, &level) in levels.iter().enumerate() {
        c.take(KEY_BYTES, "a node key")?;
        let own = c.u16("a node level")? as i16;
        if own as isize != level as isize {
            return Err(format!("node {i}: level {own} in the node, {level} in the level table"));
        }
        for l in 0..=level {
            let capacity = if l == 0 { cap0 } else { cap };
            let n = c.u32("a neighbour count")? as usize;
            if n > capacity {
                return Err(format!("node {i}, level {l}: {n} neighbours, room for {capacity}"));
            }
            let slots = c.take(capacity * SLOT_BYTES, "a neighbour list")?;
            for s in slots.chunks_exact(SLOT_BYTES).take(n) {
                let slot = u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as u64;
                if slot >= size {
                    return Err(format!("node {i}, level {l}: neighbour slot {slot} of {size} nodes"));
                }
            }
        }
    }
    if c.at != bytes.len() {
        return Err(format!("{} bytes after the last node", bytes.len() - c.at));
    }
    Ok(())
}
