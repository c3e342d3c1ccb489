use super::tests_support::render_tag;
use super::*;

#[test]
fn square_to_quad_maps_corners() {
    let q = [[10.0, 12.0], [50.0, 9.0], [55.0, 48.0], [8.0, 44.0]];
    let h = square_to_quad(&q).unwrap();
    for (k, (u, v)) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].iter().enumerate() {
        let p = apply(&h, [*u, *v]).unwrap();
        assert!((p[0] - q[k][0]).abs() < 1e-9 && (p[1] - q[k][1]).abs() < 1e-9);
    }
}

#[test]
fn decodes_every_id_in_every_rotation() {
    let base = [[14.0, 12.0], [62.0, 16.0], [60.0, 63.0], [11.0, 58.0]];
    for id in 0..16 {
        let h = square_to_quad(&base).unwrap();
        let img = render_tag(76, 76, id, &h);
        let view = ImageView::gray(&img, 76, 76).unwrap();
        for k in 0..4 {
            // Present the corners starting at a different one: the decoder must undo it.
            let mut q = base;
            q.rotate_left(k);
            let d = decode(&view, &q, &DecodeParams::default()).expect("decoded");
            assert_eq!(d.id, id);
            assert_eq!(d.corners, base, "id {id} start {k}");
            assert!(d.margin > 0.5, "margin {}", d.margin);
            // The likelihood reading: the right orientation by far more than tau_orientation, the
            // true ID its best, the same upright corners.
            let p = DecodeParams::default();
            let g = Grids::read(&view, &q, &p, &Unknown::NONE).unwrap();
            let s = soft_read(&g, &p, &Unknown::NONE, None).expect("read");
            assert!(s.llr_orientation > 3.0 * p.tau_orientation, "id {id}: {}", s.llr_orientation);
            assert_eq!(s.corners, base, "id {id} start {k}");
            assert_eq!(s.ll_id[id as usize], 0.0, "id {id}: {:?}", s.ll_id);
        }
    }
}

#[test]
fn a_rotation_prior_adds_to_the_likelihood_and_is_blind_to_a_shift() {
    let base = [[14.0, 12.0], [62.0, 16.0], [60.0, 63.0], [11.0, 58.0]];
    let h = square_to_quad(&base).unwrap();
    let img = render_tag(76, 76, 6, &h);
    let view = ImageView::gray(&img, 76, 76).unwrap();
    let p = DecodeParams::default();
    let g = Grids::read(&view, &base, &p, &Unknown::NONE).unwrap();
    let s0 = soft_read(&g, &p, &Unknown::NONE, None).expect("read");
    // An exact prediction holds about 32 nats against each quarter turn (the quad's sides are 48 px of a
    // 48 px size, sigma 12 px), more against the half turn; a common shift changes none of it.
    let exact = rotation_prior(&base, &base).unwrap();
    assert_eq!(exact[0], 0.0);
    assert!((exact[1] + 32.0).abs() < 2.0 && (exact[3] + 32.0).abs() < 2.0 && exact[2] < -50.0, "{exact:?}");
    let shifted = rotation_prior(&base, &base.map(|c| [c[0] + 9.0, c[1] - 6.0])).unwrap();
    assert!((0..4).all(|k| (exact[k] - shifted[k]).abs() < 1e-9), "{exact:?} {shifted:?}");
    // The prior adds to every hypothesis of its rotation: the posterior odds of the truth grow by at
    // least the prior's...
    let s2 = soft_read(&g, &p, &Unknown::NONE, Some(&exact)).expect("read");
    assert_eq!(s2.corners, s0.corners);
    assert!(s2.llr_orientation > s0.llr_orientation + 31.0, "{} {}", s2.llr_orientation, s0.llr_orientation);
    // ... and a prediction a quarter turn off does not turn a clear reading, it only makes it less sure.
    let turned: [[f64; 2]; 4] = std::array::from_fn(|j| base[(j + 1) % 4]);
    let s1 = soft_read(&g, &p, &Unknown::NONE, Some(&rotation_prior(&base, &turned).unwrap())).expect("read");
    assert_eq!(s1.corners, s0.corners);
    assert!(s1.llr_orientation < s0.llr_orientation - 1.0, "{} {}", s1.llr_orientation, s0.llr_orientation);
    assert!(s1.llr_orientation > p.tau_orientation);
    // A quad of another shape than the prediction's (a fragment, half its size) is not the tracked tag:
    // no prior.
    let half = base.map(|c| [0.5 * c[0] + 20.0, 0.5 * c[1] + 20.0]);
    assert!(rotation_prior(&half, &base).is_none());
}

#[test]
fn soft_read_has_no_orientation_for_a_blank_frame() {
    let base = [[14.0, 12.0], [62.0, 16.0], [60.0, 63.0], [11.0, 58.0]];
    let p = DecodeParams::default();
    // A blank white square inside a black frame has no orientation to read.
    let h = square_to_quad(&base).unwrap();
    let blank = crate::testutil::supersample(76, 76, 4, |x, y| {
        let q = h.try_inverse().unwrap() * Vector3::new(x, y, 1.0);
        let (u, v) = (q[0] / q[2], q[1] / q[2]);
        let inside = (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v);
        let inner = (0.25..0.75).contains(&u) && (0.25..0.75).contains(&v);
        if inside && !inner {
            30.0
        } else {
            220.0
        }
    });
    let view = ImageView::gray(&blank, 76, 76).unwrap();
    let g = Grids::read(&view, &base, &p, &Unknown::NONE).unwrap();
    assert!(soft_read(&g, &p, &Unknown::NONE, None).is_none_or(|s| s.llr_orientation < p.tau_orientation));
    // A track's prior separates the rotations by itself (32 nats), but the "no tag" pattern explains the
    // cells better than any tag: no reading (before that hypothesis, the prior oriented the blank frame
    // as the tracked tag).
    let exact = rotation_prior(&base, &base).unwrap();
    assert!(soft_read(&g, &p, &Unknown::NONE, Some(&exact)).is_none());
}

/// Separable box blur of radius 1, `passes` times (approximates a Gaussian of sigma ~0.8·sqrt(passes)).
fn box_blur(img: &mut [u8], w: usize, h: usize, passes: usize) {
    for _ in 0..passes {
        let src: Vec<f64> = img.iter().map(|&v| v as f64).collect();
        let mut tmp = src.clone();
        for y in 0..h {
            for x in 1..w - 1 {
                tmp[y * w + x] = (src[y * w + x - 1] + src[y * w + x] + src[y * w + x + 1]) / 3.0;
            }
        }
        for y in 1..h - 1 {
            for x in 0..w {
                img[y * w + x] = ((tmp[(y - 1) * w + x] + tmp[y * w + x] + tmp[(y + 1) * w + x]) / 3.0).round() as u8;
            }
        }
    }
}

#[test]
fn tiny_blurred_tags_decode_right_or_not_at_all() {
    // 18 px tags blurred to sigma ~1.1 px: a black ID cell among white ones is lifted past any fixed
    // threshold, so only the cross-talk model reads these; it must never read a wrong ID.
    let base = [[20.2, 19.6], [38.1, 20.4], [37.4, 38.3], [19.5, 37.7]];
    let h = square_to_quad(&base).unwrap();
    let mut right = 0;
    for id in 0..16 {
        let mut img = render_tag(58, 58, id, &h);
        box_blur(&mut img, 58, 58, 2);
        let view = ImageView::gray(&img, 58, 58).unwrap();
        if let Some(d) = decode(&view, &base, &DecodeParams::default()) {
            assert_eq!(d.id, id, "wrong id");
            right += 1;
        }
    }
    assert!(right >= 10, "only {right} of 16 read"); // 11 measured
}

/// Blur along x, then exposure `gain` clipped at 255 (an over-exposed sensor).
fn blur_then_clip(img: &mut [u8], w: usize, h: usize, len: usize, gain: f64) {
    let src = img.to_vec();
    for y in 0..h {
        for x in 0..w {
            let (lo, hi) = (x.saturating_sub(len / 2), (x + len / 2).min(w - 1));
            let m = (lo..=hi).map(|i| src[y * w + i] as f64).sum::<f64>() / (hi - lo + 1) as f64;
            img[y * w + x] = (m * gain).min(255.0) as u8;
        }
    }
}

#[test]
fn over_exposed_blur_never_reads_a_hidden_black_cell_as_white() {
    // 56 px tag (7 px cells), blurred 15 px along x then clipped at 2x exposure: a lone black ID
    // cell between white ones reads white, so without a prior every ID with one is rejected
    // (not read as the ID with that bit set); with the right ID expected, it is accepted.
    let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
    let h = square_to_quad(&base).unwrap();
    let params = DecodeParams::default();
    let mut rejected_then_expected = 0;
    for id in 0..16 {
        let mut img = render_tag(96, 96, id, &h);
        blur_then_clip(&mut img, 96, 96, 15, 2.0);
        let view = ImageView::gray(&img, 96, 96).unwrap();
        match decode_verbose(&view, &base, &params) {
            Ok(d) => assert_eq!(d.id, id, "id {id} read as {}", d.id),
            Err(_) => {
                if let Ok(d) = decode_expecting(&view, &base, &params, Some(id)) {
                    assert_eq!(d.id, id);
                    rejected_then_expected += 1;
                }
            }
        }
        // A prior never overrides black cells that are seen: ID 0 (all black) is not any other ID.
        if id == 0 {
            for other in 1..16 {
                if let Ok(d) = decode_expecting(&view, &base, &params, Some(other)) {
                    assert_eq!(d.id, 0, "ID 0 accepted as {other}");
                }
            }
        }
    }
    assert!(rejected_then_expected >= 1, "the prior never helped");
}

/// Line blur over 2n+1 pixels along (dx, dy), then exposure `gain` clipped at 255.
fn line_blur_then_clip(img: &mut [u8], w: usize, h: usize, n: i64, (dx, dy): (i64, i64), gain: f64) {
    let src = img.to_vec();
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let (mut acc, mut cnt) = (0.0, 0.0);
            for t in -n..=n {
                let (sx, sy) = (x + t * dx, y + t * dy);
                if (0..w as i64).contains(&sx) && (0..h as i64).contains(&sy) {
                    acc += src[(sy as usize) * w + sx as usize] as f64;
                    cnt += 1.0;
                }
            }
            img[(y as usize) * w + x as usize] = (acc / cnt * gain).min(255.0) as u8;
        }
    }
}

#[test]
fn hidden_cell_bound_bounds_a_lone_black_cell() {
    // The theory behind the bound, checked on renders: a lone black ID cell (IDs 7, 11, 13, 14),
    // blurred along x, y or a diagonal, or isotropically, then over-exposed and clipped, never reads
    // brighter than the bound measured on the border (cells normalised from the darkest border
    // cell, as read_with does). And the bound is not vacuous: with mild blur it is far below white.
    let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
    let h = square_to_quad(&base).unwrap();
    let mut worst_slack = f64::INFINITY;
    for id in [7u32, 11, 13, 14] {
        let up = tag::pattern(id).unwrap();
        let (br, bc) = (0..GRID * GRID)
            .map(|i| (i / GRID, i % GRID))
            .find(|&(r, c)| (3..5).contains(&r) && (3..5).contains(&c) && !up[r][c])
            .unwrap();
        for (n, dir) in [(1, (1, 0)), (4, (1, 0)), (7, (0, 1)), (5, (1, 1)), (9, (1, -1)), (12, (1, 0))] {
            for gain in [1.0, 1.4, 2.0, 3.0] {
                for iso in [0, 2] {
                    let mut img = render_tag(96, 96, id, &h);
                    box_blur(&mut img, 96, 96, iso);
                    line_blur_then_clip(&mut img, 96, 96, n, dir, gain);
                    let view = ImageView::gray(&img, 96, 96).unwrap();
                    let cells = read_cells(&view, &h, [0.0, 0.0]).unwrap();
                    let floor = (0..GRID * GRID)
                        .filter(|&i| tag::is_border(i / GRID, i % GRID))
                        .map(|i| cells[i / GRID][i % GRID])
                        .fold(f64::INFINITY, f64::min);
                    let white = (220.0 * gain).min(255.0);
                    let y = cells.map(|row| row.map(|v| (v - floor) / (white - floor)));
                    let bound = hidden_cell_bound(&y);
                    assert!(
                        y[br][bc] <= bound + 0.02,
                        "id {id} blur {n}x{dir:?} iso {iso} gain {gain}: black cell {} > bound {bound}",
                        y[br][bc]
                    );
                    worst_slack = worst_slack.min(bound - y[br][bc]);
                    if n == 1 && iso == 0 {
                        assert!(bound < 0.3, "mild blur, bound {bound}");
                    }
                }
            }
        }
    }
    assert!(worst_slack < 0.15, "the bound is never tight (slack {worst_slack}): the test is too easy");
}

#[test]
fn a_toe_shows_at_the_black_corners() {
    // Blur then gain and clipping (concave): the black orientation corners stay within the sum of
    // their two one-sided border lifts. The same blur through a steep S-curve (a toe) lifts them
    // above it. Cells normalised from the darkest border cell, as read_with does.
    let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
    let h = square_to_quad(&base).unwrap();
    let normalised = |img: &[u8]| {
        let view = ImageView::gray(img, 96, 96).unwrap();
        let cells = read_cells(&view, &h, [0.0, 0.0]).unwrap();
        let floor = (0..GRID * GRID)
            .filter(|&i| tag::is_border(i / GRID, i % GRID))
            .map(|i| cells[i / GRID][i % GRID])
            .fold(f64::INFINITY, f64::min);
        let top = cells.iter().flatten().copied().fold(f64::NEG_INFINITY, f64::max);
        cells.map(|row| row.map(|v| (v - floor) / (top - floor)))
    };
    let mut toes = 0;
    for id in [0u32, 7, 15] {
        for (passes, gain) in [(1, 1.0), (3, 1.0), (3, 1.8), (6, 1.4), (12, 1.0), (12, 1.6), (20, 1.3), (30, 1.5)] {
            let mut img = render_tag(96, 96, id, &h);
            box_blur(&mut img, 96, 96, passes);
            line_blur_then_clip(&mut img, 96, 96, 0, (1, 0), gain);
            assert!(!response_has_toe(&normalised(&img), 0.05), "id {id}, {passes} passes, gain {gain}");
            let s_curve = |v: u8| {
                let f = |x: f64| 1.0 / (1.0 + (-12.0 * (x - 0.6)).exp());
                (255.0 * (f(v as f64 / 255.0) - f(0.0)) / (f(1.0) - f(0.0))).round() as u8
            };
            let curved: Vec<u8> = img.iter().map(|&v| s_curve(v)).collect();
            toes += response_has_toe(&normalised(&curved), 0.05) as usize;
        }
    }
    // Light blur lifts nothing for the toe to squeeze; from about 0.4 cell on it shows (7 of 24).
    assert!(toes >= 5, "the S-curve showed a toe in only {toes} of 24 renders");
}

#[test]
fn rejects_blank_frame_and_flat_patch() {
    // A black frame with a white inside: all four orientation cells white.
    let (w, hh) = (60, 60);
    let mut img = vec![220u8; w * hh];
    for y in 10..50 {
        for x in 10..50 {
            let inner = (20..40).contains(&x) && (20..40).contains(&y);
            if !inner {
                img[y * w + x] = 30;
            }
        }
    }
    let view = ImageView::gray(&img, w, hh).unwrap();
    let q = [[9.5, 9.5], [49.5, 9.5], [49.5, 49.5], [9.5, 49.5]];
    assert!(decode(&view, &q, &DecodeParams::default()).is_none());
    let flat = vec![128u8; w * hh];
    let view = ImageView::gray(&flat, w, hh).unwrap();
    assert!(decode(&view, &q, &DecodeParams::default()).is_none());
}

#[test]
fn a_dark_centre_makes_a_white_reading_suspect() {
    // ID 14 (one black ID cell) blurred, over-exposed, then through a steep S-shaped tone curve: the
    // black cell's mean reads white. Where its centre still lies below the points around it the dip
    // test makes the reading suspect; where the centre is clipped too, nothing in the image shows the
    // cell (still open, docs/detect.md: measured 8 -> 6 of these 126 renders read as 15).
    let base = [[20.2, 19.6], [62.1, 20.4], [61.4, 62.3], [19.5, 61.7]];
    let h = square_to_quad(&base).unwrap();
    let lax = DecodeParams { max_dip: 10.0, ..Default::default() };
    let (mut fooled, mut wrong) = (0, 0);
    for passes in (4..=16).step_by(2) {
        for gain in [1.0, 1.5, 2.0] {
            for (k, m) in [(8.0, 0.4), (8.0, 0.5), (8.0, 0.6), (12.0, 0.4), (12.0, 0.5), (12.0, 0.6)] {
                let mut img = render_tag(82, 82, 14, &h);
                box_blur(&mut img, 82, 82, passes);
                let f = |x: f64| 1.0 / (1.0 + (-k * (x - m)).exp());
                for v in img.iter_mut() {
                    let x = (*v as f64 * gain / 255.0).min(1.0);
                    *v = ((f(x) - f(0.0)) / (f(1.0) - f(0.0)) * 255.0).round().clamp(0.0, 255.0) as u8;
                }
                let view = ImageView::gray(&img, 82, 82).unwrap();
                fooled += decode(&view, &base, &lax).is_some_and(|d| d.id == 15) as usize;
                wrong += decode(&view, &base, &DecodeParams::default()).is_some_and(|d| d.id != 14) as usize;
            }
        }
    }
    assert!(fooled >= 6 && wrong + 2 <= fooled, "fooled without the dip test {fooled}, wrong with it {wrong}");
}

#[test]
fn censored_fit_explains_clipped_cells() {
    // Cells of ID 15 (rotation 0) made by the cross-talk model with a gain that drives the white cells
    // past the clip level, then clipped at 1: the plain fit counts the clipping as misfit, the censored
    // fit (clipped cells a lower bound) explains the cells exactly, and still prefers the true rotation.
    let hyps = model::hypotheses();
    let truth = hyps.iter().position(|h| h.id == 15 && h.k == 0).unwrap();
    let th = nalgebra::SVector::<f64, 5>::new(-0.2, 0.9, 0.3, 0.3, 0.2);
    let mut z = [[0.0; GRID]; GRID];
    let mut clipped = 0u64;
    for (i, f) in hyps[truth].feats.iter().enumerate() {
        let v: f64 = (0..5).map(|j| th[j] * f[j]).sum();
        z[i / GRID][i % GRID] = v.min(1.0);
        if v >= 1.0 {
            clipped |= 1 << i;
        }
    }
    assert!(clipped.count_ones() >= 10, "{} clipped", clipped.count_ones());
    let plain = model::fit_hypotheses(&z, &Unknown::NONE);
    let cens = model::fit_hypotheses_censored(&z, &Unknown::NONE, clipped);
    let (plain_sse, cens_sse) = (plain[truth].unwrap().0, cens[truth].as_ref().unwrap().sse);
    assert!(plain_sse > 0.01 && cens_sse < 1e-6 * plain_sse, "plain {plain_sse}, censored {cens_sse}");
    let other_rotation = (0..hyps.len())
        .filter(|&i| hyps[i].k != 0)
        .filter_map(|i| cens[i].as_ref().map(|f| f.sse))
        .fold(f64::INFINITY, f64::min);
    assert!(other_rotation > 100.0 * cens_sse.max(1e-9), "{other_rotation}");
}

#[test]
fn the_quick_check_allows_the_coarse_corners_error_and_rejects_a_dark_ring_cell() {
    let p = DecodeParams::default();
    // A 12 px tag: its cells are 1.5 px wide, so coarse corners a pixel off (here the whole quad a pixel
    // up and left) put the top and left ring cells' centre samples on the border.
    let base = [[10.0, 10.0], [22.0, 10.3], [21.7, 22.0], [9.8, 21.8]];
    let coarse: [[f64; 2]; 4] = std::array::from_fn(|i| [base[i][0] - 1.0, base[i][1] - 1.0]);
    let h = square_to_quad(&base).unwrap();
    let mut first_rejected = f64::INFINITY;
    let mut without_reach = 0;
    for id in 0..16 {
        let img = render_tag(32, 32, id, &h);
        let view = ImageView::gray(&img, 32, 32).unwrap();
        // The search's error at decimate 2 (quick_reach 0.5 of a decimated pixel = 1 px) is allowed.
        assert!(quick_check(&view, &coarse, p.min_contrast, p.quick_min_ring, 1.0), "id {id}");
        without_reach += !quick_check(&view, &coarse, p.min_contrast, p.quick_min_ring, 0.0) as usize;
        let rejected_at =
            (0..=10).map(|k| k as f64 / 10.0).find(|&m| !quick_check(&view, &coarse, p.min_contrast, m, 1.0));
        first_rejected = first_rejected.min(rejected_at.unwrap_or(1.1));
    }
    assert!(first_rejected > p.quick_min_ring + 0.1, "margin: first rejected at {first_rejected}");
    assert!(without_reach >= 4, "with centre samples alone, {without_reach} of the 16 IDs would be rejected");
    // A 48 px tag with one always-white ring cell painted dark (a dark shape that is no tag): rejected on
    // its true corners, while the tag itself passes.
    let base = [[10.0, 10.0], [58.0, 11.0], [57.0, 58.0], [9.0, 57.0]];
    let h = square_to_quad(&base).unwrap();
    let mut img = render_tag(68, 68, 5, &h);
    let view = ImageView::gray(&img, 68, 68).unwrap();
    assert!(quick_check(&view, &base, p.min_contrast, p.quick_min_ring, 1.0));
    let (r, c) = tag::RING_CELLS[0];
    let hi = h.try_inverse().unwrap();
    for y in 0..68 {
        for x in 0..68 {
            let q = hi * Vector3::new(x as f64, y as f64, 1.0);
            let (u, v) = (q[0] / q[2] * 8.0, q[1] / q[2] * 8.0);
            if (c as f64 - 0.3..c as f64 + 1.3).contains(&u) && (r as f64 - 0.3..r as f64 + 1.3).contains(&v) {
                img[y * 68 + x] = 30;
            }
        }
    }
    let view = ImageView::gray(&img, 68, 68).unwrap();
    assert!(!quick_check(&view, &base, p.min_contrast, p.quick_min_ring, 1.0));
}

#[test]
fn the_corners_show_the_blur_before_any_tone_curve() {
    // A 56 px tag (7 px cells): sharp, its corners bend by under 0.15 cell (the pixels' area rounds them), through a steep
    // S-curve too; box-blurred by about 0.3 cell (6 passes of a 3x3 box: σ = 2 px) and then through the
    // S-curve, which makes the edges look sharp again, the corners still bend by over 0.2 cell (the
    // tone-free test's trigger, `min_corner_blur`), as much as without the curve.
    let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
    let h = square_to_quad(&base).unwrap();
    let s_curve = |v: u8| {
        let f = |x: f64| 1.0 / (1.0 + (-12.0 * (x - 0.5)).exp());
        (255.0 * (f(v as f64 / 255.0) - f(0.0)) / (f(1.0) - f(0.0))).round() as u8
    };
    let bend =
        |img: &[u8]| corner_blur(&ImageView::gray(img, 96, 96).unwrap(), &base, &Unknown::NONE).expect("measured");
    for id in [3u32, 15] {
        let sharp = render_tag(96, 96, id, &h);
        let curved: Vec<u8> = sharp.iter().map(|&v| s_curve(v)).collect();
        assert!(bend(&sharp) < 0.15 && bend(&curved) < 0.15, "id {id}: {} {}", bend(&sharp), bend(&curved));
        let mut blurred = sharp.clone();
        box_blur(&mut blurred, 96, 96, 6);
        let curved: Vec<u8> = blurred.iter().map(|&v| s_curve(v)).collect();
        let (b, c) = (bend(&blurred), bend(&curved));
        assert!(b > 0.2 && c > 0.2 && (b - c).abs() < 0.1, "id {id}: blurred {b}, then the S-curve {c}");
    }
}
