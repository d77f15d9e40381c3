//! Tokens of a selection, each with the 1-based character where it starts.

/// A token.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Token {
    /// A column name (letters, digits, `_`; not starting with a digit).
    Ident(String),
    /// A quoted string, quotes removed and doubled quotes undone.
    Str(String),
    /// A number as written (parsed by the parser, which knows the sign).
    Num(String),
    LParen,
    RParen,
    Comma,
    Minus,
    /// `=`, `==`, `!=`, `<>`, `<`, `<=`, `>`, `>=` as written.
    Op(&'static str),
    /// A keyword, lower-cased: and, or, not, in, is, null, true, false, contains.
    Keyword(&'static str),
}

impl Token {
    /// The token as the user wrote it, for messages.
    pub(super) fn describe(&self) -> String {
        match self {
            Token::Ident(name) => format!("`{name}`"),
            Token::Str(s) => format!("'{}'", s.replace('\'', "''")),
            Token::Num(n) => n.clone(),
            Token::LParen => "`(`".into(),
            Token::RParen => "`)`".into(),
            Token::Comma => "`,`".into(),
            Token::Minus => "`-`".into(),
            Token::Op(op) => format!("`{op}`"),
            Token::Keyword(k) => format!("`{k}`"),
        }
    }
}

const KEYWORDS: [&str; 9] = ["and", "or", "not", "in", "is", "null", "true", "false", "contains"];

/// A lexing failure: where, what was expected, what came.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct LexError {
    pub(super) position: usize,
    pub(super) expected: String,
    pub(super) got: String,
}

/// The tokens of `text` with their positions, or the first character that starts none.
#[expect(clippy::too_many_lines, reason = "one match over the first character of each token")]
pub(super) fn tokens(text: &str) -> Result<Vec<(usize, Token)>, LexError> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while let Some(&c) = chars.get(i) {
        let position = i + 1;
        let next = chars.get(i + 1).copied();
        match c {
            c if c.is_whitespace() => {
                i += 1;
                continue;
            }
            '(' | ')' | ',' | '-' => {
                out.push((
                    position,
                    match c {
                        '(' => Token::LParen,
                        ')' => Token::RParen,
                        ',' => Token::Comma,
                        _ => Token::Minus,
                    },
                ));
                i += 1;
            }
            '=' | '!' | '<' | '>' => {
                let (op, len) = match (c, next) {
                    ('=', Some('=')) => ("==", 2),
                    ('=', _) => ("=", 1),
                    ('!', Some('=')) => ("!=", 2),
                    ('<', Some('>')) => ("<>", 2),
                    ('<', Some('=')) => ("<=", 2),
                    ('<', _) => ("<", 1),
                    ('>', Some('=')) => (">=", 2),
                    ('>', _) => (">", 1),
                    _ => {
                        return Err(LexError {
                            position,
                            expected: "`!=`".into(),
                            got: "`!`".into(),
                        });
                    }
                };
                out.push((position, Token::Op(op)));
                i += len;
            }
            '\'' | '"' => {
                let quote = c;
                let mut value = String::new();
                let mut j = i + 1;
                loop {
                    match chars.get(j) {
                        None => {
                            return Err(LexError {
                                position: chars.len() + 1,
                                expected: format!("a closing {quote} for the string opened at character {position}"),
                                got: "the end".into(),
                            });
                        }
                        Some(&q) if q == quote => {
                            // A doubled quote is one quote inside the string.
                            if chars.get(j + 1) == Some(&quote) {
                                value.push(quote);
                                j += 2;
                            } else {
                                j += 1;
                                break;
                            }
                        }
                        Some(&other) => {
                            value.push(other);
                            j += 1;
                        }
                    }
                }
                out.push((position, Token::Str(value)));
                i = j;
            }
            c if c.is_ascii_digit() || (c == '.' && next.is_some_and(|n| n.is_ascii_digit())) => {
                let start = i;
                let digits = |j: &mut usize| {
                    while chars.get(*j).is_some_and(char::is_ascii_digit) {
                        *j += 1;
                    }
                };
                let mut j = i;
                digits(&mut j);
                if chars.get(j) == Some(&'.') {
                    j += 1;
                    digits(&mut j);
                }
                if matches!(chars.get(j), Some('e' | 'E')) {
                    let mut k = j + 1;
                    if matches!(chars.get(k), Some('+' | '-')) {
                        k += 1;
                    }
                    if chars.get(k).is_some_and(char::is_ascii_digit) {
                        j = k;
                        digits(&mut j);
                    }
                }
                let written: String = chars.get(start..j).map(|s| s.iter().collect()).unwrap_or_default();
                out.push((position, Token::Num(written)));
                i = j;
            }
            c if c.is_alphabetic() || c == '_' => {
                let start = i;
                let mut j = i;
                while chars.get(j).is_some_and(|c| c.is_alphanumeric() || *c == '_') {
                    j += 1;
                }
                let word: String = chars.get(start..j).map(|s| s.iter().collect()).unwrap_or_default();
                let lower = word.to_lowercase();
                let token = match KEYWORDS.iter().find(|k| **k == lower) {
                    Some(keyword) => Token::Keyword(keyword),
                    None => Token::Ident(word),
                };
                out.push((position, token));
                i = j;
            }
            other => {
                return Err(LexError {
                    position,
                    expected: "a column, a value, an operator or a parenthesis".into(),
                    got: format!("`{other}`"),
                });
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_carry_their_character_positions() {
        let got = tokens("Valid AND fps>=29.97 or task = 'it''s' or x <> -1e3").unwrap();
        let expected = vec![
            (1, Token::Ident("Valid".into())),
            (7, Token::Keyword("and")),
            (11, Token::Ident("fps".into())),
            (14, Token::Op(">=")),
            (16, Token::Num("29.97".into())),
            (22, Token::Keyword("or")),
            (25, Token::Ident("task".into())),
            (30, Token::Op("=")),
            (32, Token::Str("it's".into())),
            (40, Token::Keyword("or")),
            (43, Token::Ident("x".into())),
            (45, Token::Op("<>")),
            (48, Token::Minus),
            (49, Token::Num("1e3".into())),
        ];
        assert_eq!(got, expected);
        // Positions count characters, not bytes.
        assert_eq!(tokens("task = 'é' or").unwrap().last().map(|t| t.0), Some(12));
        assert_eq!(tokens("fps ; 3").unwrap_err().position, 5);
        assert_eq!(tokens("a ! b").unwrap_err().got, "`!`");
    }
}
