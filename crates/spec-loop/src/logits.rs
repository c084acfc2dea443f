//! Greedy reference tokens from logits, with NaN detection.

/// A row of logits contained NaN or +∞ (or was empty); the model output cannot be trusted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("logits row {row} is invalid: {reason}")]
pub struct LogitsError {
    /// Row index (node or position) of the bad logits.
    pub row: usize,
    /// What was wrong.
    pub reason: String,
}

/// Index of the largest logit (first on ties, like `torch.argmax`). NaN or +∞ anywhere is an
/// error; −∞ is allowed (masked vocabulary entries).
pub fn argmax(row: &[f32], row_index: usize) -> Result<u32, LogitsError> {
    if row.is_empty() {
        return Err(LogitsError {
            row: row_index,
            reason: "empty row".into(),
        });
    }
    let mut best = 0usize;
    let mut best_v = f32::NEG_INFINITY;
    let mut bad = false;
    for (i, &v) in row.iter().enumerate() {
        // One branch-light pass: NaN and +inf are flagged, the max tracked otherwise.
        bad |= v.is_nan() | (v == f32::INFINITY);
        if v > best_v {
            best_v = v;
            best = i;
        }
    }
    if bad {
        let (i, v) = row
            .iter()
            .enumerate()
            .find(|(_, v)| v.is_nan() || **v == f32::INFINITY)
            .map(|(i, v)| (i, *v))
            .unwrap_or((0, f32::NAN));
        return Err(LogitsError {
            row: row_index,
            reason: format!("entry {i} is {v}"),
        });
    }
    if best_v == f32::NEG_INFINITY {
        return Err(LogitsError {
            row: row_index,
            reason: "every entry is -inf".into(),
        });
    }
    Ok(best as u32)
}

/// Argmax of every row of a `[rows, vocab]` matrix into `out`.
pub fn argmax_rows(logits: &[f32], vocab: usize, out: &mut Vec<u32>) -> Result<(), LogitsError> {
    out.clear();
    if vocab == 0 || !logits.len().is_multiple_of(vocab) {
        return Err(LogitsError {
            row: 0,
            reason: format!("{} values do not split into rows of {vocab}", logits.len()),
        });
    }
    for (i, row) in logits.chunks_exact(vocab).enumerate() {
        out.push(argmax(row, i)?);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_maximum_wins() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, -1.0], 0), Ok(1));
    }

    #[test]
    fn nan_and_positive_infinity_are_errors() {
        assert!(argmax(&[1.0, f32::NAN], 4).unwrap_err().row == 4);
        assert!(argmax(&[1.0, f32::INFINITY], 0).is_err());
        assert!(argmax(&[f32::NEG_INFINITY; 3], 0).is_err());
        assert_eq!(argmax(&[f32::NEG_INFINITY, 0.0], 0), Ok(1));
    }

    #[test]
    fn rows_are_split_by_vocab() {
        let mut out = Vec::new();
        argmax_rows(&[0.0, 1.0, 2.0, 0.0], 2, &mut out).unwrap();
        assert_eq!(out, vec![1, 0]);
        assert!(argmax_rows(&[0.0; 3], 2, &mut out).is_err());
    }
}
