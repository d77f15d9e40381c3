//! The syntax tree of a selection and its recursive-descent parser, which also checks each
//! comparison against its column's type (a number column takes numbers, a list column
//! `contains`), so that a tree that parses evaluates without type errors.

use std::fmt;

use super::lexer::{LexError, Token, tokens};

/// What a column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColumnKind {
    /// Text (ids, labels, names).
    Text,
    /// A number (rates, counts, metrics).
    Number,
    /// true or false.
    Bool,
    /// A list of names (`contains`).
    TextList,
}

macro_rules! columns {
    ($($variant:ident => $name:literal, $kind:ident, $nullable:literal;)*) => {
        /// A column of the `episodes` table, named as the table (and its SQL views) names it.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Column {
            $(
                #[doc = concat!("`", $name, "`")]
                $variant,
            )*
        }

        impl Column {
            /// Every column a selection may name, in the table's order.
            pub const ALL: &'static [Column] = &[$(Column::$variant),*];

            /// The column's name in the table.
            pub fn name(self) -> &'static str {
                match self { $(Column::$variant => $name),* }
            }

            /// What it holds.
            pub fn kind(self) -> ColumnKind {
                match self { $(Column::$variant => ColumnKind::$kind),* }
            }

            /// Whether it can be null (metrics before `touchline quality` ran, say).
            pub fn nullable(self) -> bool {
                match self { $(Column::$variant => $nullable),* }
            }
        }
    };
}

columns! {
    EpisodeId => "episode_id", Text, false;
    System => "system", Text, false;
    Task => "task", Text, false;
    Operator => "operator", Text, true;
    SourceSha256 => "source_sha256", Text, false;
    SourceName => "source_name", Text, false;
    Fps => "fps", Number, false;
    FrameCount => "frame_count", Number, false;
    DurationS => "duration_s", Number, false;
    Arms => "arms", Number, false;
    Valid => "valid", Bool, false;
    InvalidReason => "invalid_reason", Text, true;
    Success => "success", Bool, true;
    JointNames => "joint_names", TextList, false;
    ForceSensors => "force_sensors", TextList, false;
    MediaStreams => "media_streams", TextList, false;
    LostFraction => "lost_fraction", Number, true;
    InterpolatedFraction => "interpolated_fraction", Number, true;
    LongestGapS => "longest_gap_s", Number, true;
    SpeedOutliers => "speed_outliers", Number, true;
    HampelOutliers => "hampel_outliers", Number, true;
    JerkRms => "jerk_rms", Number, true;
    Sparc => "sparc", Number, true;
    IdleFraction => "idle_fraction", Number, true;
    GripperNoiseMm => "gripper_noise_mm", Number, true;
    PathLengthM => "path_length_m", Number, true;
    JointJerkRms => "joint_jerk_rms", Number, true;
    JointSparc => "joint_sparc", Number, true;
    JointIdleFraction => "joint_idle_fraction", Number, true;
    JointPathLengthRad => "joint_path_length_rad", Number, true;
    Tags => "tags", TextList, false;
}

impl Column {
    /// The column named `name` (case-insensitive, as SQL's unquoted names).
    pub fn named(name: &str) -> Option<Column> {
        let lower = name.to_lowercase();
        Column::ALL.iter().copied().find(|c| c.name() == lower)
    }
}

/// A value written in a selection.
#[derive(Debug, Clone, PartialEq)]
pub enum Literal {
    /// A string.
    Str(String),
    /// A finite number.
    Num(f64),
    /// true or false.
    Bool(bool),
}

/// A comparison operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Comparison {
    /// `=` (also `==`).
    Eq,
    /// `!=` (also `<>`).
    Ne,
    /// `<`.
    Lt,
    /// `<=`.
    Le,
    /// `>`.
    Gt,
    /// `>=`.
    Ge,
}

impl Comparison {
    fn from_token(op: &str) -> Option<Comparison> {
        Some(match op {
            "=" | "==" => Comparison::Eq,
            "!=" | "<>" => Comparison::Ne,
            "<" => Comparison::Lt,
            "<=" => Comparison::Le,
            ">" => Comparison::Gt,
            ">=" => Comparison::Ge,
            _ => return None,
        })
    }

    fn symbol(self) -> &'static str {
        match self {
            Comparison::Eq => "=",
            Comparison::Ne => "!=",
            Comparison::Lt => "<",
            Comparison::Le => "<=",
            Comparison::Gt => ">",
            Comparison::Ge => ">=",
        }
    }
}

/// A selection's syntax tree.
#[derive(Debug, Clone, PartialEq)]
pub enum Expr {
    /// Both.
    And(Box<Expr>, Box<Expr>),
    /// Either.
    Or(Box<Expr>, Box<Expr>),
    /// Not.
    Not(Box<Expr>),
    /// A boolean column on its own (`valid`).
    Truthy(Column),
    /// `column op value`.
    Compare(Column, Comparison, Literal),
    /// `column [not] in (values)`.
    In {
        /// The column.
        column: Column,
        /// The values (at least one, of the column's type).
        values: Vec<Literal>,
        /// `not in`.
        negated: bool,
    },
    /// `column is [not] null`.
    IsNull {
        /// The column.
        column: Column,
        /// `is not null`.
        negated: bool,
    },
    /// `column [not] contains value` (list columns).
    Contains {
        /// The column.
        column: Column,
        /// The name looked for.
        value: String,
        /// `not contains`.
        negated: bool,
    },
}

impl fmt::Display for Literal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Literal::Str(s) => write!(f, "'{}'", s.replace('\'', "''")),
            // `{:?}` keeps enough digits to read back the same f64.
            Literal::Num(n) => write!(f, "{n:?}"),
            Literal::Bool(b) => write!(f, "{b}"),
        }
    }
}

impl Expr {
    /// How tightly the expression binds: `or` 1, `and` 2, `not` 3, a predicate 4.
    fn precedence(&self) -> u8 {
        match self {
            Expr::Or(..) => 1,
            Expr::And(..) => 2,
            Expr::Not(_) => 3,
            _ => 4,
        }
    }

    /// Writes the expression, in parentheses where it binds less tightly than `at_least`.
    fn write_at(&self, f: &mut fmt::Formatter<'_>, at_least: u8) -> fmt::Result {
        if self.precedence() < at_least {
            write!(f, "(")?;
            self.write_at(f, 0)?;
            return write!(f, ")");
        }
        let not = |negated: bool| if negated { "not " } else { "" };
        match self {
            // Chains are left-nested as parsed: a right operand of the same operator keeps
            // its parentheses, so the text parses back to the same tree.
            Expr::Or(a, b) => {
                a.write_at(f, 1)?;
                f.write_str(" or ")?;
                b.write_at(f, 2)
            }
            Expr::And(a, b) => {
                a.write_at(f, 2)?;
                f.write_str(" and ")?;
                b.write_at(f, 3)
            }
            Expr::Not(a) => {
                f.write_str("not ")?;
                a.write_at(f, 3)
            }
            Expr::Truthy(c) => f.write_str(c.name()),
            Expr::Compare(c, op, v) => write!(f, "{} {} {v}", c.name(), op.symbol()),
            Expr::In {
                column,
                values,
                negated,
            } => {
                let values: Vec<String> = values.iter().map(ToString::to_string).collect();
                write!(f, "{} {}in ({})", column.name(), not(*negated), values.join(", "))
            }
            Expr::IsNull { column, negated } => write!(f, "{} is {}null", column.name(), not(*negated)),
            Expr::Contains { column, value, negated } => write!(
                f,
                "{} {}contains {}",
                column.name(),
                not(*negated),
                Literal::Str(value.clone())
            ),
        }
    }
}

/// The canonical text: parentheses only where the tree needs them, so it parses back to the
/// same tree and nests no deeper than any text that parses to it.
impl fmt::Display for Expr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.write_at(f, 0)
    }
}

/// A parse failure: the 1-based character, what was expected, what came.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct ParseError {
    pub(super) position: usize,
    pub(super) expected: String,
    pub(super) got: String,
}

impl From<LexError> for ParseError {
    fn from(e: LexError) -> Self {
        ParseError {
            position: e.position,
            expected: e.expected,
            got: e.got,
        }
    }
}

/// Deeper nesting than this is refused (a selection is a line, not a program; the bound keeps
/// the recursion of parser and evaluator off the end of the stack).
const MAX_DEPTH: usize = 64;

/// At most this many predicates (`and`/`or` chains nest as deep as they are long).
const MAX_TERMS: usize = 256;

/// Parses a whole selection.
pub(super) fn parse(text: &str) -> Result<Expr, ParseError> {
    let tokens = tokens(text)?;
    let end = text.chars().count() + 1;
    let mut parser = Parser {
        tokens,
        at: 0,
        end,
        depth: 0,
        terms: 0,
    };
    let expr = parser.or()?;
    match parser.peek() {
        None => Ok(expr),
        Some((position, token)) => Err(ParseError {
            position,
            expected: "`and`, `or` or the end".into(),
            got: token.describe(),
        }),
    }
}

struct Parser {
    tokens: Vec<(usize, Token)>,
    at: usize,
    /// The position just past the text (where "the end" is reported).
    end: usize,
    depth: usize,
    terms: usize,
}

impl Parser {
    fn peek(&self) -> Option<(usize, &Token)> {
        self.tokens.get(self.at).map(|(p, t)| (*p, t))
    }

    fn keyword(&mut self, word: &str) -> bool {
        if matches!(self.peek(), Some((_, Token::Keyword(k))) if *k == word) {
            self.at += 1;
            true
        } else {
            false
        }
    }

    fn error(&self, expected: impl Into<String>) -> ParseError {
        let (position, got) = match self.peek() {
            Some((position, token)) => (position, token.describe()),
            None => (self.end, "the end".to_owned()),
        };
        ParseError {
            position,
            expected: expected.into(),
            got,
        }
    }

    fn or(&mut self) -> Result<Expr, ParseError> {
        let mut left = self.and()?;
        while self.keyword("or") {
            let right = self.and()?;
            left = Expr::Or(Box::new(left), Box::new(right));
        }
        Ok(left)
    }

    fn and(&mut self) -> Result<Expr, ParseError> {
        let mut left = self.unary()?;
        while self.keyword("and") {
            let right = self.unary()?;
            left = Expr::And(Box::new(left), Box::new(right));
        }
        Ok(left)
    }

    fn unary(&mut self) -> Result<Expr, ParseError> {
        let nests = matches!(self.peek(), Some((_, Token::LParen | Token::Keyword("not"))));
        if !nests {
            return self.predicate();
        }
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(self.error(format!("at most {MAX_DEPTH} nested `not`s and parentheses")));
        }
        let expr = if self.keyword("not") {
            self.unary().map(|e| Expr::Not(Box::new(e)))
        } else {
            self.at += 1;
            self.or().and_then(|inner| match self.peek() {
                Some((_, Token::RParen)) => {
                    self.at += 1;
                    Ok(inner)
                }
                _ => Err(self.error("`)`")),
            })
        };
        self.depth -= 1;
        expr
    }

    fn column(&mut self) -> Result<Column, ParseError> {
        match self.peek() {
            Some((_, Token::Ident(name))) => match Column::named(name) {
                Some(column) => {
                    self.at += 1;
                    Ok(column)
                }
                None => {
                    let names: Vec<&str> = Column::ALL.iter().map(|c| c.name()).collect();
                    Err(self.error(format!("a column of the episodes table ({})", names.join(", "))))
                }
            },
            _ => Err(self.error("a column, `not` or `(`")),
        }
    }

    fn predicate(&mut self) -> Result<Expr, ParseError> {
        self.terms += 1;
        if self.terms > MAX_TERMS {
            return Err(self.error(format!("at most {MAX_TERMS} comparisons")));
        }
        let column = self.column()?;
        let kind = column.kind();
        match self.peek() {
            Some((_, Token::Op(op))) => {
                let op = Comparison::from_token(op).ok_or_else(|| self.error("a comparison"))?;
                if kind == ColumnKind::TextList {
                    return Err(self.error(format!("`contains` after the list column {}", column.name())));
                }
                self.at += 1;
                let value = self.literal(column)?;
                Ok(Expr::Compare(column, op, value))
            }
            Some((_, Token::Keyword("is"))) => {
                self.at += 1;
                let negated = self.keyword("not");
                if self.keyword("null") {
                    Ok(Expr::IsNull { column, negated })
                } else {
                    Err(self.error("`null`"))
                }
            }
            Some((_, Token::Keyword("in" | "not" | "contains"))) => {
                let negated = self.keyword("not");
                if self.keyword("in") {
                    self.in_list(column, negated)
                } else if self.keyword("contains") {
                    if kind != ColumnKind::TextList {
                        return Err(ParseError {
                            position: self.tokens.get(self.at.saturating_sub(1)).map_or(self.end, |t| t.0),
                            expected: format!(
                                "a comparison, `in` or `is` after {} (`contains` takes a list column)",
                                column.name()
                            ),
                            got: "`contains`".into(),
                        });
                    }
                    match self.peek() {
                        Some((_, Token::Str(value))) => {
                            let value = value.clone();
                            self.at += 1;
                            Ok(Expr::Contains { column, value, negated })
                        }
                        _ => Err(self.error("a string")),
                    }
                } else {
                    Err(self.error("`in` or `contains` after `not`"))
                }
            }
            _ if kind == ColumnKind::Bool => Ok(Expr::Truthy(column)),
            _ => Err(self.error(match kind {
                ColumnKind::TextList => format!("`contains` after the list column {}", column.name()),
                _ => format!(
                    "a comparison (=, !=, <, <=, >, >=), `in` or `is` after {}",
                    column.name()
                ),
            })),
        }
    }

    fn in_list(&mut self, column: Column, negated: bool) -> Result<Expr, ParseError> {
        if column.kind() == ColumnKind::TextList {
            return Err(self.error(format!("`contains` after the list column {}", column.name())));
        }
        match self.peek() {
            Some((_, Token::LParen)) => self.at += 1,
            _ => return Err(self.error("`(` opening the list of values")),
        }
        let mut values = vec![self.literal(column)?];
        loop {
            match self.peek() {
                Some((_, Token::Comma)) => {
                    self.at += 1;
                    values.push(self.literal(column)?);
                }
                Some((_, Token::RParen)) => {
                    self.at += 1;
                    return Ok(Expr::In {
                        column,
                        values,
                        negated,
                    });
                }
                _ => return Err(self.error("`,` or `)`")),
            }
        }
    }

    /// A value of `column`'s type.
    fn literal(&mut self, column: Column) -> Result<Literal, ParseError> {
        let expected = match column.kind() {
            ColumnKind::Text => "a string ('...' or \"...\")",
            ColumnKind::Number => "a number",
            ColumnKind::Bool => "true or false",
            ColumnKind::TextList => "a string",
        };
        let wrong = |parser: &Parser| parser.error(format!("{expected} for {}", column.name()));
        match (column.kind(), self.peek()) {
            (ColumnKind::Text, Some((_, Token::Str(s)))) => {
                let value = Literal::Str(s.clone());
                self.at += 1;
                Ok(value)
            }
            (ColumnKind::Bool, Some((_, Token::Keyword(k @ ("true" | "false"))))) => {
                let value = Literal::Bool(*k == "true");
                self.at += 1;
                Ok(value)
            }
            (ColumnKind::Number, Some((_, Token::Minus | Token::Num(_)))) => {
                let negative = matches!(self.peek(), Some((_, Token::Minus)));
                if negative {
                    self.at += 1;
                }
                match self.peek() {
                    Some((_, Token::Num(written))) => match written.parse::<f64>() {
                        Ok(n) if n.is_finite() => {
                            self.at += 1;
                            Ok(Literal::Num(if negative { -n } else { n }))
                        }
                        _ => Err(self.error(format!("a finite number for {}", column.name()))),
                    },
                    _ => Err(self.error(format!("a number after `-` for {}", column.name()))),
                }
            }
            _ => Err(wrong(self)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn column() -> impl Strategy<Value = Column> {
        proptest::sample::select(Column::ALL.to_vec())
    }

    fn literal_for(column: Column) -> BoxedStrategy<Literal> {
        match column.kind() {
            ColumnKind::Text | ColumnKind::TextList => "[a-z' \"é_.]{0,8}".prop_map(Literal::Str).boxed(),
            ColumnKind::Number => (-1e6f64..1e6).prop_map(Literal::Num).boxed(),
            ColumnKind::Bool => any::<bool>().prop_map(Literal::Bool).boxed(),
        }
    }

    fn comparison() -> impl Strategy<Value = Comparison> {
        proptest::sample::select(vec![
            Comparison::Eq,
            Comparison::Ne,
            Comparison::Lt,
            Comparison::Le,
            Comparison::Gt,
            Comparison::Ge,
        ])
    }

    fn leaf() -> BoxedStrategy<Expr> {
        column()
            .prop_flat_map(|c| {
                let string = || "[a-z' _]{0,6}".boxed();
                match c.kind() {
                    ColumnKind::TextList => (string(), any::<bool>())
                        .prop_map(move |(value, negated)| Expr::Contains {
                            column: c,
                            value,
                            negated,
                        })
                        .boxed(),
                    ColumnKind::Bool => prop_oneof![
                        Just(Expr::Truthy(c)),
                        (comparison(), literal_for(c)).prop_map(move |(op, v)| Expr::Compare(c, op, v)),
                        any::<bool>().prop_map(move |negated| Expr::IsNull { column: c, negated }),
                    ]
                    .boxed(),
                    _ => prop_oneof![
                        (comparison(), literal_for(c)).prop_map(move |(op, v)| Expr::Compare(c, op, v)),
                        (proptest::collection::vec(literal_for(c), 1..4), any::<bool>()).prop_map(
                            move |(values, negated)| Expr::In {
                                column: c,
                                values,
                                negated
                            }
                        ),
                        any::<bool>().prop_map(move |negated| Expr::IsNull { column: c, negated }),
                    ]
                    .boxed(),
                }
            })
            .boxed()
    }

    fn expr() -> impl Strategy<Value = Expr> {
        leaf().prop_recursive(4, 24, 2, |inner| {
            prop_oneof![
                (inner.clone(), inner.clone()).prop_map(|(a, b)| Expr::And(Box::new(a), Box::new(b))),
                (inner.clone(), inner.clone()).prop_map(|(a, b)| Expr::Or(Box::new(a), Box::new(b))),
                inner.prop_map(|a| Expr::Not(Box::new(a))),
            ]
        })
    }

    proptest! {
        #[test]
        fn the_canonical_text_parses_back_to_the_same_tree(e in expr()) {
            let text = e.to_string();
            prop_assert_eq!(parse(&text), Ok(e), "{}", text);
        }

        #[test]
        fn any_text_parses_or_fails_with_a_position_inside_it(text in "\\PC{0,40}") {
            if let Err(e) = parse(&text) {
                prop_assert!((1..=text.chars().count() + 1).contains(&e.position), "{:?}", e);
                prop_assert!(!e.expected.is_empty() && !e.got.is_empty());
            }
        }
    }

    #[test]
    fn and_binds_tighter_than_or_and_not_tighter_than_both() {
        let tree = parse("not valid or fps > 1 and arms = 2").unwrap();
        assert_eq!(tree.to_string(), "not valid or fps > 1.0 and arms = 2.0", "{tree:?}");
        let grouped = parse("not (valid or fps > 1) and (arms = 2 or (arms = 1 or arms = 3))").unwrap();
        assert_eq!(
            grouped.to_string(),
            "not (valid or fps > 1.0) and (arms = 2.0 or (arms = 1.0 or arms = 3.0))",
            "{grouped:?}"
        );
    }

    #[test]
    fn nesting_is_bounded() {
        let deep = format!("{}valid{}", "(".repeat(200), ")".repeat(200));
        let err = parse(&deep).unwrap_err();
        assert!(err.expected.contains("nested"), "{err:?}");
        assert_eq!(
            parse(&format!("{}valid{}", "(".repeat(20), ")".repeat(20))),
            Ok(Expr::Truthy(Column::Valid))
        );
        // As deep as allowed, and the canonical text of that parses too.
        let deepest = format!("{}valid{}", "(not ".repeat(32), ")".repeat(32));
        let tree = parse(&deepest).unwrap();
        assert_eq!(parse(&tree.to_string()), Ok(tree));
        let long_chain = vec!["valid"; 256].join(" and ");
        let tree = parse(&long_chain).unwrap();
        assert_eq!(parse(&tree.to_string()), Ok(tree));
        let long = vec!["valid"; 300].join(" and ");
        let err = parse(&long).unwrap_err();
        assert!(err.expected.contains("256 comparisons"), "{err:?}");
    }
}
