//! Matrix Market (NIST) text output of a PPE system, so frozen systems can be reproduced and
//! fed to external solvers (algebraic multigrid libraries, for instance) unchanged.

use crate::linalg::CsrMatrix;
use std::io::{self, Write};

/// `%%MatrixMarket matrix coordinate real symmetric`: the lower triangle, 1-based indices.
pub fn write_symmetric_matrix(
    out: &mut impl Write,
    a: &CsrMatrix,
    comment: &str,
) -> io::Result<()> {
    writeln!(out, "%%MatrixMarket matrix coordinate real symmetric")?;
    for line in comment.lines() {
        writeln!(out, "% {line}")?;
    }
    let lower: usize = (0..a.rows)
        .map(|r| {
            (a.row_start[r]..a.row_start[r + 1])
                .filter(|&k| a.col[k] as usize <= r)
                .count()
        })
        .sum();
    writeln!(out, "{} {} {}", a.rows, a.rows, lower)?;
    for r in 0..a.rows {
        for k in a.row_start[r]..a.row_start[r + 1] {
            let c = a.col[k] as usize;
            if c <= r {
                writeln!(out, "{} {} {:.17e}", r + 1, c + 1, a.val[k])?;
            }
        }
    }
    Ok(())
}

/// `%%MatrixMarket matrix array real general`: one column.
pub fn write_vector(out: &mut impl Write, v: &[f64], comment: &str) -> io::Result<()> {
    writeln!(out, "%%MatrixMarket matrix array real general")?;
    for line in comment.lines() {
        writeln!(out, "% {line}")?;
    }
    writeln!(out, "{} 1", v.len())?;
    for x in v {
        writeln!(out, "{x:.17e}")?;
    }
    Ok(())
}

/// Read back a symmetric coordinate file written by [`write_symmetric_matrix`] as a full CSR.
pub fn read_symmetric_matrix(text: &str) -> Result<CsrMatrix, String> {
    let mut lines = text.lines().filter(|l| !l.starts_with('%'));
    let header = lines.next().ok_or("missing size line")?;
    let dims: Vec<usize> = header
        .split_whitespace()
        .map(|t| t.parse().map_err(|_| "bad size line"))
        .collect::<Result<_, _>>()?;
    if dims.len() != 3 || dims[0] != dims[1] {
        return Err("expected `n n nnz`".into());
    }
    let n = dims[0];
    let mut rows: Vec<Vec<(u32, f64)>> = vec![vec![]; n];
    for line in lines {
        let t: Vec<&str> = line.split_whitespace().collect();
        if t.len() != 3 {
            return Err(format!("bad entry line `{line}`"));
        }
        let r: usize = t[0].parse::<usize>().map_err(|_| "bad row")? - 1;
        let c: usize = t[1].parse::<usize>().map_err(|_| "bad column")? - 1;
        let v: f64 = t[2].parse().map_err(|_| "bad value")?;
        rows[r].push((c as u32, v));
        if r != c {
            rows[c].push((r as u32, v));
        }
    }
    let mut a = CsrMatrix {
        rows: n,
        row_start: vec![0],
        ..Default::default()
    };
    for mut row in rows {
        row.sort_unstable_by_key(|e| e.0);
        for (c, v) in row {
            a.col.push(c);
            a.val.push(v);
        }
        a.row_start.push(a.col.len());
    }
    Ok(a)
}
