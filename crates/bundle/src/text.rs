//! Text taken from a bundle: which characters a value may hold, and how a finding
//! quotes what it found.

use crate::issue::Reason;

/// The first control character of `s` (C0 U+0000–U+001F, DEL, C1 U+0080–U+009F) with
/// its 0-based character index, skipping tab, line feed and carriage return when
/// `multiline`. Names, ids and line numbers hold none: they are shown, compared and
/// stored as text (PostgreSQL cannot store U+0000 at all).
pub(crate) fn control_char(s: &str, multiline: bool) -> Option<(usize, char)> {
    s.chars()
        .enumerate()
        .find(|&(_, c)| c.is_control() && !(multiline && matches!(c, '\t' | '\n' | '\r')))
}

/// [`Reason::ControlCharacter`] for `s`, if it holds one.
pub(crate) fn control_reason(s: &str, multiline: bool) -> Option<Reason> {
    control_char(s, multiline).map(|(at, c)| Reason::ControlCharacter {
        character: format!("U+{:04X}", u32::from(c)),
        at_char: at as u64,
    })
}

/// Longest excerpt of found text in a finding, bytes.
pub(crate) const EXCERPT_BYTES: usize = 80;

/// `s` as a finding quotes it: control characters escaped (`\u{0}`), then cut to at
/// most [`EXCERPT_BYTES`] at a character boundary.
pub(crate) fn excerpt(s: &str) -> String {
    let mut out = String::with_capacity(s.len().min(EXCERPT_BYTES));
    for c in s.chars() {
        let piece: String = if c.is_control() {
            c.escape_unicode().collect()
        } else {
            c.into()
        };
        if out.len() + piece.len() > EXCERPT_BYTES {
            break;
        }
        out.push_str(&piece);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_found_where_they_are() {
        assert_eq!(control_char("5510", false), None);
        assert_eq!(control_char("55\u{0}10", false), Some((2, '\u{0}')));
        assert_eq!(control_char("äö\u{7f}", false), Some((2, '\u{7f}')));
        assert_eq!(control_char("a\u{85}", false), Some((1, '\u{85}')));
        assert_eq!(control_char("line 1\nline 2\t.", true), None);
        assert_eq!(control_char("line 1\nline 2", false), Some((6, '\n')));
        assert_eq!(control_char("x\u{1b}[31m", true), Some((1, '\u{1b}')));
    }

    /// Property: an excerpt is valid UTF-8 of at most 80 bytes without a control
    /// character, and a prefix of the text when the text has none, for every cut of
    /// multi-byte text (String::truncate panics off a boundary).
    #[test]
    fn excerpts_cut_at_character_boundaries_and_escape_controls() {
        let text = "äöü€𝄞x".repeat(20);
        for n in 0..text.len() {
            let Some(s) = text.get(..n) else { continue };
            let e = excerpt(s);
            assert!(e.len() <= EXCERPT_BYTES && s.starts_with(&e));
            assert!(e.len() + 4 > EXCERPT_BYTES.min(s.len()), "cut too short");
        }
        let e = excerpt("a\u{0}b");
        assert_eq!(e, "a\\u{0}b");
        assert_eq!(control_char(&e, false), None);
    }
}
