//! A walk over a DICOM file's element headers before dicom-object parses it: every defined
//! length must fit in what is left of its container, sequences nest at most [`MAX_DEPTH`]
//! deep, and the transfer syntax is one whose data set we read. dicom-parser reserves a
//! value's declared length before reading it, so a 200-byte file declaring a 4 GB element
//! would make it allocate 4 GB (found by fuzzing); and it recurses into sequences, so deep
//! nesting could exhaust the stack. Only headers are read here, no values but the transfer
//! syntax UID.

use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry};
use dicom_core::{Tag, VR};
use dicom_dictionary_std::StandardDataDictionary;

/// Deepest nesting of sequences accepted (a SEG uses three levels).
pub(crate) const MAX_DEPTH: u32 = 16;

const UNDEFINED: u32 = 0xFFFF_FFFF;
const ITEM: Tag = Tag(0xFFFE, 0xE000);
const ITEM_END: Tag = Tag(0xFFFE, 0xE00D);
const SEQUENCE_END: Tag = Tag(0xFFFE, 0xE0DD);

/// Implicit VR Little Endian.
pub(crate) const IMPLICIT_LE: &str = "1.2.840.10008.1.2";
/// Explicit VR Little Endian.
pub(crate) const EXPLICIT_LE: &str = "1.2.840.10008.1.2.1";

struct Walk<'a> {
    b: &'a [u8],
}

fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

/// An element header: tag, whether it opens a sequence, its length, the header's size.
struct Header {
    tag: Tag,
    sequence: bool,
    len: u32,
    size: usize,
}

impl Walk<'_> {
    fn header(&self, at: usize, explicit: bool) -> Result<Header, String> {
        let short = || format!("the file ends inside an element header at byte {at}");
        let tag = Tag(
            u16_at(self.b, at).ok_or_else(short)?,
            u16_at(self.b, at + 2).ok_or_else(short)?,
        );
        if tag.group() == 0xFFFE {
            // Items and delimiters have no VR in any transfer syntax.
            let len = u32_at(self.b, at + 4).ok_or_else(short)?;
            return Ok(Header {
                tag,
                sequence: false,
                len,
                size: 8,
            });
        }
        if explicit {
            let vr = self.b.get(at + 4..at + 6).ok_or_else(short)?;
            // The VRs with a 2-byte length; any other, unknown ones included, has the 4-byte
            // form (dicom-parser reads an unknown VR as UN).
            let long = !matches!(
                vr,
                b"AE"
                    | b"AS"
                    | b"AT"
                    | b"CS"
                    | b"DA"
                    | b"DS"
                    | b"DT"
                    | b"FL"
                    | b"FD"
                    | b"IS"
                    | b"LO"
                    | b"LT"
                    | b"PN"
                    | b"SH"
                    | b"SL"
                    | b"SS"
                    | b"ST"
                    | b"TM"
                    | b"UI"
                    | b"UL"
                    | b"US"
            );
            if long {
                let len = u32_at(self.b, at + 8).ok_or_else(short)?;
                // UN of undefined length is a sequence in implicit VR (PS3.5 6.2.2).
                let sequence = vr == b"SQ" || (vr == b"UN" && len == UNDEFINED);
                Ok(Header {
                    tag,
                    sequence,
                    len,
                    size: 12,
                })
            } else {
                let len = u16_at(self.b, at + 6).ok_or_else(short)?;
                Ok(Header {
                    tag,
                    sequence: false,
                    len: u32::from(len),
                    size: 8,
                })
            }
        } else {
            let len = u32_at(self.b, at + 4).ok_or_else(short)?;
            let sequence = StandardDataDictionary
                .by_tag(tag)
                .is_some_and(|e| matches!(e.vr().relaxed(), VR::SQ))
                || (len == UNDEFINED && tag != Tag(0x7FE0, 0x0010));
            Ok(Header {
                tag,
                sequence,
                len,
                size: 8,
            })
        }
    }

    /// The end of a value of `len` starting at `start`, inside `limit`.
    fn value_end(&self, tag: Tag, start: usize, len: u32, limit: usize) -> Result<usize, String> {
        let end = start as u64 + u64::from(len);
        if end > limit as u64 {
            return Err(format!(
                "element ({:04X},{:04X}) declares {len} bytes, but only {} are left in its container",
                tag.group(),
                tag.element(),
                limit.saturating_sub(start)
            ));
        }
        Ok(end as usize)
    }

    /// A data set from `at` up to `end` (defined length) or up to its item delimiter
    /// (`end: None` inside an item; at the top level, `to_eof`). Returns where it ends.
    fn dataset(
        &self,
        mut at: usize,
        end: Option<usize>,
        explicit: bool,
        depth: u32,
        to_eof: bool,
    ) -> Result<usize, String> {
        let limit = end.unwrap_or(self.b.len());
        loop {
            if at == limit && (end.is_some() || to_eof) {
                return Ok(at);
            }
            if at > limit {
                return Err(format!("an element runs past its container at byte {at}"));
            }
            let h = self.header(at, explicit)?;
            let start = at + h.size;
            if h.tag == ITEM_END {
                if end.is_none() && !to_eof {
                    return Ok(start);
                }
                return Err(format!("an item delimiter outside an item at byte {at}"));
            }
            if h.tag.group() == 0xFFFE {
                return Err(format!("an item tag outside a sequence at byte {at}"));
            }
            at = if h.sequence {
                // The items of an explicit-VR UN sequence are implicit VR.
                let inner =
                    explicit && !(h.len == UNDEFINED && self.b.get(at + 4..at + 6) == Some(b"UN"));
                if h.len == UNDEFINED {
                    self.items(start, None, inner, depth + 1, limit)?
                } else {
                    let e = self.value_end(h.tag, start, h.len, limit)?;
                    self.items(start, Some(e), inner, depth + 1, limit)?;
                    e
                }
            } else if h.len == UNDEFINED {
                // Encapsulated pixel data: fragments of defined length.
                self.fragments(start, limit)?
            } else {
                self.value_end(h.tag, start, h.len, limit)?
            };
        }
    }

    fn items(
        &self,
        mut at: usize,
        end: Option<usize>,
        explicit: bool,
        depth: u32,
        limit: usize,
    ) -> Result<usize, String> {
        if depth > MAX_DEPTH {
            return Err(format!("sequences nest deeper than {MAX_DEPTH} levels"));
        }
        let limit = end.unwrap_or(limit);
        loop {
            if Some(at) == end {
                return Ok(at);
            }
            let h = self.header(at, explicit)?;
            let start = at + h.size;
            if h.tag == SEQUENCE_END && end.is_none() {
                return Ok(start);
            }
            if h.tag != ITEM {
                return Err(format!("expected a sequence item at byte {at}"));
            }
            at = if h.len == UNDEFINED {
                self.dataset(start, None, explicit, depth, false)?
            } else {
                let e = self.value_end(h.tag, start, h.len, limit)?;
                self.dataset(start, Some(e), explicit, depth, false)?
            };
            if at > limit {
                return Err(format!(
                    "a sequence item runs past its container at byte {at}"
                ));
            }
        }
    }

    fn fragments(&self, mut at: usize, limit: usize) -> Result<usize, String> {
        loop {
            let h = self.header(at, true)?;
            let start = at + h.size;
            if h.tag == SEQUENCE_END {
                return Ok(start);
            }
            if h.tag != ITEM || h.len == UNDEFINED {
                return Err(format!("expected a pixel data fragment at byte {at}"));
            }
            at = self.value_end(h.tag, start, h.len, limit)?;
        }
    }
}

/// Walk `body` (a PS3.10 file from its `DICM` magic): the file meta group, then the data set
/// in its transfer syntax. Returns the transfer syntax UID, or what is wrong.
pub(crate) fn check(body: &[u8]) -> Result<String, String> {
    if !body.starts_with(b"DICM") {
        return Err("no DICM magic: not a DICOM file".into());
    }
    let w = Walk { b: body };
    let mut at = 4;
    let mut ts: Option<String> = None;
    // The file meta group: explicit VR little endian, group 0002.
    while u16_at(body, at) == Some(0x0002) {
        let h = w.header(at, true)?;
        let start = at + h.size;
        if h.len == UNDEFINED || h.sequence {
            return Err("a file meta element of undefined length".into());
        }
        let end = w.value_end(h.tag, start, h.len, body.len())?;
        if h.tag == Tag(0x0002, 0x0010) {
            let uid = String::from_utf8_lossy(&body[start..end]);
            // Bounded: it is repeated in messages.
            ts = Some(uid.trim_end_matches(['\0', ' ']).chars().take(64).collect());
        }
        at = end;
    }
    let ts = ts.ok_or("the file meta group has no Transfer Syntax UID (0002,0010)")?;
    let explicit = match ts.as_str() {
        EXPLICIT_LE => true,
        IMPLICIT_LE => false,
        // Not walked: read_volume refuses these before parsing.
        _ => return Ok(ts),
    };
    w.dataset(at, None, explicit, 0, true)?;
    Ok(ts)
}
