//! A seeded byte mutator: the classic havoc moves of AFL and libFuzzer (bit flips,
//! interesting values, inserts, deletes, copies, splices with other corpus entries) plus
//! number swaps for text formats. Deterministic: the same seed gives the same inputs.

/// The workspace's SplitMix64 stream ([`magvlaq_data::rng`]), seeded directly.
#[derive(Debug, Clone)]
pub struct Rng(magvlaq_data::rng::SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(magvlaq_data::rng::SplitMix64::from_state(seed))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    fn byte(&mut self) -> u8 {
        self.next_u64() as u8
    }
}

/// Byte values that break length and sign checks.
const INTERESTING_8: [u8; 9] = [0, 1, 0x7f, 0x80, 0xff, b'0', b'-', b'.', b'\n'];
/// 32-bit values that break sizes, counts and offsets (little-endian when written).
const INTERESTING_32: [u32; 10] =
    [0, 1, 0x7fff_ffff, 0x8000_0000, 0xffff_ffff, 0xffff, 0x1_0000, 0x7f80_0000, 0xff80_0000, 0x7fc0_0000];
/// Text numbers that break parsers: overflow, NaN, infinity, negative zero, huge exponents.
const INTERESTING_TEXT: [&[u8]; 14] = [
    b"0",
    b"-1",
    b"-0",
    b"NaN",
    b"inf",
    b"-inf",
    b"1e309",
    b"-1e309",
    b"4294967296",
    b"18446744073709551616",
    b"99999999999999999999999",
    b"1e-400",
    b"0x10",
    b"",
];
/// Largest input a mutation may grow to.
pub const MAX_INPUT_BYTES: usize = 1 << 20;

/// One mutated copy of `base`, with `others` (the corpus) for splices.
pub fn mutate(rng: &mut Rng, base: &[u8], others: &[Vec<u8>]) -> Vec<u8> {
    let mut out = base.to_vec();
    // Stacked moves, as AFL's havoc: 1 to 8 of them.
    let moves = 1 + rng.below(8);
    for _ in 0..moves {
        mutate_once(rng, &mut out, others);
    }
    out.truncate(MAX_INPUT_BYTES);
    out
}

fn mutate_once(rng: &mut Rng, out: &mut Vec<u8>, others: &[Vec<u8>]) {
    let len = out.len();
    match rng.below(12) {
        // Flip one bit.
        0 if len > 0 => {
            let i = rng.below(len);
            out[i] ^= 1 << rng.below(8);
        }
        // A random byte.
        1 if len > 0 => {
            let i = rng.below(len);
            out[i] = rng.byte();
        }
        // An interesting byte.
        2 if len > 0 => {
            let i = rng.below(len);
            out[i] = INTERESTING_8[rng.below(INTERESTING_8.len())];
        }
        // An interesting 32-bit value.
        3 if len >= 4 => {
            let i = rng.below(len - 3);
            let v = INTERESTING_32[rng.below(INTERESTING_32.len())];
            out[i..i + 4].copy_from_slice(&v.to_le_bytes());
        }
        // Delete a range.
        4 if len > 0 => {
            let i = rng.below(len);
            let n = 1 + rng.below((len - i).min(64));
            out.drain(i..i + n);
        }
        // Insert random bytes.
        5 => {
            let i = rng.below(len + 1);
            let n = 1 + rng.below(16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.byte()).collect();
            out.splice(i..i, bytes);
        }
        // Copy a range of the input elsewhere in it.
        6 if len > 1 => {
            let src = rng.below(len);
            let n = 1 + rng.below((len - src).min(64));
            let chunk = out[src..src + n].to_vec();
            let dst = rng.below(len + 1);
            out.splice(dst..dst, chunk);
        }
        // Splice: this input's head with another's tail.
        7 if !others.is_empty() => {
            let other = &others[rng.below(others.len())];
            let cut = rng.below(len + 1);
            let from = rng.below(other.len() + 1);
            out.truncate(cut);
            out.extend_from_slice(&other[from..]);
        }
        // Replace a run of number characters with an interesting number.
        8 if len > 0 => replace_number(rng, out),
        // Truncate.
        9 if len > 0 => {
            let n = rng.below(len);
            out.truncate(n);
        }
        // Repeat a short chunk many times (long lines, deep nesting).
        10 if len > 0 => {
            let i = rng.below(len);
            let n = 1 + rng.below((len - i).min(4));
            let chunk = out[i..i + n].to_vec();
            let times = 1 + rng.below(256);
            let rep: Vec<u8> = chunk.iter().copied().cycle().take(n * times).collect();
            out.splice(i..i, rep);
        }
        // Set a random byte to an ASCII structural character.
        _ if len > 0 => {
            const STRUCTURAL: &[u8] = b"{}[]\":,@ \t\r\n-+eE";
            let i = rng.below(len);
            out[i] = STRUCTURAL[rng.below(STRUCTURAL.len())];
        }
        _ => out.push(rng.byte()),
    }
}

/// Replaces the number (digits, sign, dot, exponent) at a random place with one of
/// [`INTERESTING_TEXT`]; inserts one when the input has no digits.
fn replace_number(rng: &mut Rng, out: &mut Vec<u8>) {
    let digits: Vec<usize> = out.iter().enumerate().filter(|(_, b)| b.is_ascii_digit()).map(|(i, _)| i).collect();
    let with = INTERESTING_TEXT[rng.below(INTERESTING_TEXT.len())];
    if digits.is_empty() {
        let i = rng.below(out.len() + 1);
        out.splice(i..i, with.iter().copied());
        return;
    }
    let at = digits[rng.below(digits.len())];
    let numeric = |b: u8| b.is_ascii_digit() || matches!(b, b'-' | b'+' | b'.' | b'e' | b'E');
    let mut start = at;
    while start > 0 && numeric(out[start - 1]) {
        start -= 1;
    }
    let mut end = at;
    while end < out.len() && numeric(out[end]) {
        end += 1;
    }
    out.splice(start..end, with.iter().copied());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_inputs_and_inputs_change() {
        let base = b"48.98 8.39 116.3 0 0 1.25".to_vec();
        let run = |seed| {
            let mut rng = Rng::new(seed);
            (0..200).map(|_| mutate(&mut rng, &base, &[b"other".to_vec()])).collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
        let changed = run(7).iter().filter(|m| **m != base).count();
        assert!(changed > 190, "{changed} of 200 inputs differ from the seed");
        assert!(run(7).iter().all(|m| m.len() <= MAX_INPUT_BYTES));
    }

    #[test]
    fn numbers_are_replaced_whole() {
        let mut rng = Rng::new(3);
        for _ in 0..50 {
            let mut v = b"a 12.5e3 b".to_vec();
            replace_number(&mut rng, &mut v);
            let s = String::from_utf8(v).unwrap();
            assert!(s.starts_with("a ") && s.ends_with(" b"), "{s}");
            assert!(!s.contains("12.5e3"), "{s}");
        }
    }
}
