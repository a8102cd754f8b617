//! SentencePiece models read directly (`paligemma_tokenizer.model`, the protobuf openpi and RLinf ship),
//! with SentencePiece's own BPE encoding, so the ids are the ones `sentencepiece.SentencePieceProcessor`
//! gives: normalise (identity rule, optional dummy prefix, whitespace escaped to `▁`), split into characters
//! (user-defined symbols whole), repeatedly merge the adjacent pair whose concatenation is the
//! highest-scoring piece (leftmost on ties), and spell every piece that is not in the vocabulary as its
//! UTF-8 bytes (`<0xXX>`) when the model has byte fallback, else as `<unk>`.
//!
//! Only what encoding needs is read; a normaliser with a precompiled character map (NFKC rules) is refused
//! by name rather than approximated.

use crate::error::{Error, Result};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// `ModelProto.SentencePiece.Type`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PieceType {
    Normal,
    Unknown,
    Control,
    UserDefined,
    Unused,
    Byte,
}

#[derive(Debug, Clone)]
struct Piece {
    piece: String,
    score: f32,
    kind: PieceType,
}

pub struct SentencePiece {
    pieces: Vec<Piece>,
    /// NORMAL, USER_DEFINED and UNUSED pieces (what merges may form).
    vocab: HashMap<String, u32>,
    /// CONTROL, UNKNOWN and BYTE pieces.
    reserved: HashMap<String, u32>,
    user_defined: Vec<String>,
    unk_id: u32,
    /// `TrainerSpec.bos_id` (PaliGemma: 2); `None` when the model has none (−1).
    bos_id: Option<u32>,
    byte_fallback: bool,
    add_dummy_prefix: bool,
    remove_extra_whitespaces: bool,
    escape_whitespaces: bool,
    path: PathBuf,
}

/// A minimal protobuf reader: (field number, payload) pairs of one message.
struct Fields<'a> {
    buf: &'a [u8],
}

enum Value<'a> {
    Varint(u64),
    Fixed32(u32),
    Fixed64,
    Bytes(&'a [u8]),
}

impl<'a> Fields<'a> {
    fn varint(&mut self) -> Option<u64> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&b, rest) = self.buf.split_first()?;
            self.buf = rest;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Some(v);
            }
        }
        None
    }

    /// The next field, `Some(Err)` on malformed input.
    fn next_field(&mut self) -> Option<std::result::Result<(u64, Value<'a>), String>> {
        if self.buf.is_empty() {
            return None;
        }
        let Some(key) = self.varint() else { return Some(Err("truncated field key".into())) };
        let (field, wire) = (key >> 3, key & 7);
        let v = match wire {
            0 => match self.varint() {
                Some(v) => Value::Varint(v),
                None => return Some(Err("truncated varint".into())),
            },
            1 => {
                if self.buf.len() < 8 {
                    return Some(Err("truncated fixed64".into()));
                }
                self.buf = &self.buf[8..];
                Value::Fixed64
            }
            2 => {
                let Some(n) = self.varint().and_then(|n| usize::try_from(n).ok()).filter(|&n| n <= self.buf.len()) else {
                    return Some(Err("length-delimited field runs past the end".into()));
                };
                let (b, rest) = self.buf.split_at(n);
                self.buf = rest;
                Value::Bytes(b)
            }
            5 => {
                if self.buf.len() < 4 {
                    return Some(Err("truncated fixed32".into()));
                }
                let (b, rest) = self.buf.split_at(4);
                self.buf = rest;
                Value::Fixed32(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            }
            w => return Some(Err(format!("unsupported wire type {w}"))),
        };
        Some(Ok((field, v)))
    }
}

fn fields(buf: &[u8]) -> Fields<'_> {
    Fields { buf }
}

impl SentencePiece {
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = crate::fsio::read_regular(path, crate::fsio::MAX_TEXT_BYTES)?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses a serialised `ModelProto` (`origin` names it in errors).
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self> {
        let bad = |msg: String| Error::Tokenizer { path: origin.into(), msg: format!("not a SentencePiece model: {msg}") };
        let mut pieces = Vec::new();
        let (mut model_type, mut byte_fallback, mut bos) = (1u64, false, 1i64);
        let (mut add_dummy_prefix, mut remove_extra_whitespaces, mut escape_whitespaces) = (true, true, true);
        let (mut norm_name, mut charsmap_len) = (String::new(), 0usize);
        let mut top = fields(bytes);
        while let Some(f) = top.next_field() {
            match f.map_err(bad)? {
                (1, Value::Bytes(b)) => {
                    let mut p = Piece { piece: String::new(), score: 0.0, kind: PieceType::Normal };
                    let mut it = fields(b);
                    while let Some(g) = it.next_field() {
                        match g.map_err(bad)? {
                            (1, Value::Bytes(s)) => p.piece = String::from_utf8(s.to_vec()).map_err(|_| bad("a piece is not UTF-8".into()))?,
                            (2, Value::Fixed32(x)) => p.score = f32::from_bits(x),
                            (3, Value::Varint(t)) => {
                                p.kind = match t {
                                    1 => PieceType::Normal,
                                    2 => PieceType::Unknown,
                                    3 => PieceType::Control,
                                    4 => PieceType::UserDefined,
                                    5 => PieceType::Unused,
                                    6 => PieceType::Byte,
                                    t => return Err(bad(format!("piece type {t}"))),
                                }
                            }
                            _ => {}
                        }
                    }
                    pieces.push(p);
                }
                (2, Value::Bytes(b)) => {
                    let mut it = fields(b);
                    while let Some(g) = it.next_field() {
                        match g.map_err(bad)? {
                            (3, Value::Varint(t)) => model_type = t,
                            (35, Value::Varint(v)) => byte_fallback = v != 0,
                            (41, Value::Varint(v)) => bos = v as i32 as i64,
                            _ => {}
                        }
                    }
                }
                (3, Value::Bytes(b)) => {
                    let mut it = fields(b);
                    while let Some(g) = it.next_field() {
                        match g.map_err(bad)? {
                            (1, Value::Bytes(s)) => norm_name = String::from_utf8_lossy(s).into_owned(),
                            (2, Value::Bytes(s)) => charsmap_len = s.len(),
                            (3, Value::Varint(v)) => add_dummy_prefix = v != 0,
                            (4, Value::Varint(v)) => remove_extra_whitespaces = v != 0,
                            (5, Value::Varint(v)) => escape_whitespaces = v != 0,
                            _ => {}
                        }
                    }
                }
                _ => {}
            }
        }
        if pieces.is_empty() {
            return Err(bad("no pieces".into()));
        }
        if model_type != 2 {
            let name = match model_type {
                1 => "unigram",
                3 => "word",
                4 => "char",
                _ => "unknown",
            };
            return Err(Error::Tokenizer { path: origin.into(), msg: format!("a {name} SentencePiece model; robofft reads BPE models (PaliGemma's is BPE)") });
        }
        if charsmap_len > 0 {
            return Err(Error::Tokenizer {
                path: origin.into(),
                msg: format!(
                    "its normaliser `{norm_name}` needs a precompiled character map, which robofft does not implement (PaliGemma's normaliser is `identity`)"
                ),
            });
        }
        let (mut vocab, mut reserved, mut user_defined, mut unk_id) = (HashMap::new(), HashMap::new(), Vec::new(), None);
        for (i, p) in pieces.iter().enumerate() {
            let id = i as u32;
            match p.kind {
                PieceType::Normal | PieceType::UserDefined | PieceType::Unused => {
                    vocab.insert(p.piece.clone(), id);
                }
                PieceType::Unknown | PieceType::Control | PieceType::Byte => {
                    reserved.insert(p.piece.clone(), id);
                }
            }
            if p.kind == PieceType::UserDefined {
                user_defined.push(p.piece.clone());
            }
            if p.kind == PieceType::Unknown {
                unk_id = Some(id);
            }
        }
        // Longest user-defined symbol first, so a prefix match takes the whole symbol.
        user_defined.sort_by_key(|s| std::cmp::Reverse(s.len()));
        let unk_id = unk_id.ok_or_else(|| bad("no <unk> piece".into()))?;
        let bos_id = u32::try_from(bos).ok().filter(|&b| (b as usize) < pieces.len());
        Ok(Self {
            pieces,
            vocab,
            reserved,
            user_defined,
            unk_id,
            bos_id,
            byte_fallback,
            add_dummy_prefix,
            remove_extra_whitespaces,
            escape_whitespaces,
            path: origin.into(),
        })
    }

    /// The beginning-of-sentence id the model was trained with.
    pub fn bos_id(&self) -> Option<u32> {
        self.bos_id
    }

    pub fn vocab_size(&self) -> usize {
        self.pieces.len()
    }

    /// The id of `piece` (reserved pieces first, as SentencePiece looks them up), if it has one.
    pub fn piece_to_id(&self, piece: &str) -> Option<u32> {
        self.reserved.get(piece).or_else(|| self.vocab.get(piece)).copied()
    }

    pub fn id_to_piece(&self, id: u32) -> Option<&str> {
        self.pieces.get(id as usize).map(|p| p.piece.as_str())
    }

    fn normalize(&self, text: &str) -> String {
        let mut s = text.to_string();
        if self.remove_extra_whitespaces {
            s = s.split(' ').filter(|w| !w.is_empty()).collect::<Vec<_>>().join(" ");
        }
        if self.add_dummy_prefix && !s.is_empty() {
            s.insert(0, ' ');
        }
        if self.escape_whitespaces {
            s = s.replace(' ', "\u{2581}");
        }
        s
    }

    /// The ids SentencePiece's `encode` gives for `text` (no BOS/EOS).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let norm = self.normalize(text);
        // Initial symbols: user-defined symbols whole, otherwise one character each.
        let mut symbols: Vec<String> = Vec::new();
        let mut rest = norm.as_str();
        while let Some(c) = rest.chars().next() {
            let len = self.user_defined.iter().find(|u| rest.starts_with(u.as_str())).map_or(c.len_utf8(), |u| u.len());
            symbols.push(rest[..len].to_string());
            rest = &rest[len..];
        }
        // Merges, best first: (−score, left position) in an ordered set so the best pair is the first.
        // A merge invalidates the pairs around it; they are re-scored.
        let score_of = |a: &str, b: &str| -> Option<f32> {
            let joined = format!("{a}{b}");
            self.vocab.get(&joined).map(|&id| self.pieces[id as usize].score)
        };
        let mut alive: Vec<Option<String>> = symbols.into_iter().map(Some).collect();
        let (mut prev, mut next): (Vec<isize>, Vec<usize>) = ((0..alive.len() as isize).map(|i| i - 1).collect(), (1..=alive.len()).collect());
        let key = |score: f32, left: usize| (std::cmp::Reverse(ordered(score)), left);
        let mut agenda: BTreeSet<((std::cmp::Reverse<u32>, usize), usize)> = BTreeSet::new();
        let mut pair_score: HashMap<usize, f32> = HashMap::new();
        let n = alive.len();
        let push = |agenda: &mut BTreeSet<_>, pair_score: &mut HashMap<usize, f32>, alive: &[Option<String>], next: &[usize], left: usize| {
            let right = next[left];
            if right >= n {
                return;
            }
            if let (Some(a), Some(b)) = (&alive[left], &alive[right]) {
                if let Some(s) = score_of(a, b) {
                    agenda.insert((key(s, left), right));
                    pair_score.insert(left, s);
                }
            }
        };
        for i in 0..n.saturating_sub(1) {
            push(&mut agenda, &mut pair_score, &alive, &next, i);
        }
        while let Some(best) = agenda.pop_first() {
            let ((_, left), right) = best;
            // A stale entry: its left symbol changed or its right neighbour is no longer this one.
            if alive[left].is_none() || alive[right].is_none() || next[left] != right {
                continue;
            }
            let merged = format!("{}{}", alive[left].take().unwrap_or_default(), alive[right].take().unwrap_or_default());
            alive[left] = Some(merged);
            // Unlink `right`.
            let after = next[right];
            next[left] = after;
            if after < n {
                prev[after] = left as isize;
            }
            // Drop the pairs that used the old symbols and score the new neighbours.
            if let Some(s) = pair_score.remove(&left) {
                agenda.remove(&(key(s, left), right));
            }
            if let Some(s) = pair_score.remove(&right) {
                agenda.remove(&(key(s, right), after));
            }
            let p = prev[left];
            if p >= 0 {
                let p = p as usize;
                if let Some(s) = pair_score.remove(&p) {
                    agenda.remove(&(key(s, p), left));
                }
                push(&mut agenda, &mut pair_score, &alive, &next, p);
            }
            push(&mut agenda, &mut pair_score, &alive, &next, left);
        }
        let mut ids = Vec::new();
        let mut i = 0;
        while i < n {
            let piece = alive[i].as_deref().unwrap_or_default();
            match self.piece_to_id(piece) {
                Some(id) if self.pieces[id as usize].kind != PieceType::Unused => ids.push(id),
                _ if self.byte_fallback => {
                    for b in piece.bytes() {
                        let name = format!("<0x{b:02X}>");
                        ids.push(self.reserved.get(&name).copied().ok_or_else(|| Error::Tokenizer {
                            path: self.path.clone(),
                            msg: format!("byte fallback needs the piece {name}, which the model lacks"),
                        })?);
                    }
                }
                _ => {
                    // Consecutive unknowns collapse into one <unk>, as SentencePiece does.
                    if ids.last() != Some(&self.unk_id) {
                        ids.push(self.unk_id);
                    }
                }
            }
            i = next[i];
        }
        Ok(ids)
    }
}

/// An f32 as a u32 whose order is the float order (for scores in an ordered set).
fn ordered(x: f32) -> u32 {
    let b = x.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}
