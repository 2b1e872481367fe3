//! Minimum-cost assignment (the linear sum assignment problem), as scipy's `linear_sum_assignment`
//! solves it for the agent loss's Hungarian matching.
//!
//! Shortest augmenting paths with dual potentials (the Jonker–Volgenant form of the Hungarian
//! method), O(n²·m) for an n×m cost matrix with n ≤ m. A wider-than-tall matrix is solved as given, a
//! taller one through its transpose, so every row (or every column) is assigned, as in scipy.

/// Why a cost matrix cannot be assigned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssignmentError {
    /// A row has a different length than the first.
    #[error("cost matrix row {row} has {len} columns, row 0 has {expected}")]
    Ragged {
        /// The offending row.
        row: usize,
        /// Its length.
        len: usize,
        /// The first row's length.
        expected: usize,
    },
    /// A cost is NaN or infinite.
    #[error("cost matrix entry ({row}, {col}) is not finite")]
    NonFinite {
        /// Row of the entry.
        row: usize,
        /// Column of the entry.
        col: usize,
    },
}

/// Solves `min Σ cost[r][c(r)]` over one-to-one assignments and returns the pairs `(row, col)` sorted
/// by row, `min(rows, cols)` of them (scipy's `row_ind, col_ind`).
pub fn linear_sum_assignment(cost: &[Vec<f64>]) -> Result<Vec<(usize, usize)>, AssignmentError> {
    let rows = cost.len();
    let cols = cost.first().map_or(0, Vec::len);
    for (r, row) in cost.iter().enumerate() {
        if row.len() != cols {
            return Err(AssignmentError::Ragged { row: r, len: row.len(), expected: cols });
        }
        if let Some(c) = row.iter().position(|v| !v.is_finite()) {
            return Err(AssignmentError::NonFinite { row: r, col: c });
        }
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    if rows <= cols {
        let col_of_row = solve(rows, cols, |r, c| cost[r][c]);
        Ok(col_of_row.into_iter().enumerate().collect())
    } else {
        let row_of_col = solve(cols, rows, |c, r| cost[r][c]);
        let mut pairs: Vec<(usize, usize)> = row_of_col.into_iter().enumerate().map(|(c, r)| (r, c)).collect();
        pairs.sort_unstable();
        Ok(pairs)
    }
}

/// The n ≤ m case: returns the column of each of the `n` rows. Indices are 1-based inside (0 is the
/// virtual start column), as in the textbook formulation.
fn solve(n: usize, m: usize, a: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    // u: row potentials, v: column potentials, p[j]: row matched to column j (0 = none).
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut p = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=m {
                if !used[j] {
                    let cur = a(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        // Flip the augmenting path back to the start.
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut col_of_row = vec![0usize; n];
    for j in 1..=m {
        if p[j] != 0 {
            col_of_row[p[j] - 1] = j - 1;
        }
    }
    col_of_row
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::weights::Prng;

    fn total(cost: &[Vec<f64>], pairs: &[(usize, usize)]) -> f64 {
        pairs.iter().map(|&(r, c)| cost[r][c]).sum()
    }

    /// The optimum by enumerating every injective map of rows to columns (small sizes only).
    fn brute(cost: &[Vec<f64>]) -> f64 {
        fn go(cost: &[Vec<f64>], r: usize, used: &mut Vec<bool>, acc: f64, best: &mut f64) {
            if r == cost.len() {
                *best = best.min(acc);
                return;
            }
            for c in 0..used.len() {
                if !used[c] {
                    used[c] = true;
                    go(cost, r + 1, used, acc + cost[r][c], best);
                    used[c] = false;
                }
            }
        }
        let rows = cost.len();
        let cols = cost[0].len();
        if rows > cols {
            let t: Vec<Vec<f64>> = (0..cols).map(|c| (0..rows).map(|r| cost[r][c]).collect()).collect();
            return brute(&t);
        }
        let mut best = f64::INFINITY;
        go(cost, 0, &mut vec![false; cols], 0.0, &mut best);
        best
    }

    #[test]
    fn matches_exhaustive_search_on_random_matrices() {
        let mut rng = Prng::new(11);
        for trial in 0..300 {
            let rows = 1 + (rng.next_u64() % 6) as usize;
            let cols = 1 + (rng.next_u64() % 6) as usize;
            // Integer costs in some trials so that ties occur.
            let ints = trial % 3 == 0;
            let cost: Vec<Vec<f64>> = (0..rows)
                .map(|_| {
                    (0..cols).map(|_| if ints { (rng.next_u64() % 4) as f64 } else { rng.normal() * 10.0 }).collect()
                })
                .collect();
            let pairs = linear_sum_assignment(&cost).unwrap();
            assert_eq!(pairs.len(), rows.min(cols));
            let mut rs: Vec<usize> = pairs.iter().map(|p| p.0).collect();
            let mut cs: Vec<usize> = pairs.iter().map(|p| p.1).collect();
            assert!(rs.windows(2).all(|w| w[0] < w[1]), "rows sorted and distinct");
            cs.sort_unstable();
            cs.dedup();
            assert_eq!(cs.len(), pairs.len(), "columns distinct");
            rs.dedup();
            let want = brute(&cost);
            assert!((total(&cost, &pairs) - want).abs() < 1e-9, "trial {trial}: {} vs {want}", total(&cost, &pairs));
        }
    }

    #[test]
    fn known_example_and_edge_cases() {
        // scipy's documented example: rows 0,1,2 → cols 1,0,2, cost 5.
        let cost = vec![vec![4.0, 1.0, 3.0], vec![2.0, 0.0, 5.0], vec![3.0, 2.0, 2.0]];
        assert_eq!(linear_sum_assignment(&cost).unwrap(), vec![(0, 1), (1, 0), (2, 2)]);
        assert!(linear_sum_assignment(&[]).unwrap().is_empty());
        assert_eq!(linear_sum_assignment(&[vec![-3.0]]).unwrap(), vec![(0, 0)]);
        let e = linear_sum_assignment(&[vec![1.0, 2.0], vec![1.0]]).unwrap_err();
        assert_eq!(e, AssignmentError::Ragged { row: 1, len: 1, expected: 2 });
        let e = linear_sum_assignment(&[vec![1.0, f64::NAN]]).unwrap_err();
        assert_eq!(e, AssignmentError::NonFinite { row: 0, col: 1 });
    }

    #[test]
    fn thirty_by_thirty_is_optimal_against_every_swap() {
        // No pair swap improves a 30×30 optimum (a necessary condition checkable at that size).
        let mut rng = Prng::new(5);
        let cost: Vec<Vec<f64>> = (0..30).map(|_| (0..30).map(|_| rng.uniform() * 100.0).collect()).collect();
        let pairs = linear_sum_assignment(&cost).unwrap();
        for a in 0..30 {
            for b in a + 1..30 {
                let (ca, cb) = (pairs[a].1, pairs[b].1);
                let now = cost[a][ca] + cost[b][cb];
                let swapped = cost[a][cb] + cost[b][ca];
                assert!(now <= swapped + 1e-9);
            }
        }
    }
}
