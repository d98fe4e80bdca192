use super::*;

fn grey(w: i32, h: i32) -> Mat {
    Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(128.0)).unwrap()
}

fn square(w: u32, h: u32, x0: u32, y0: u32, side: u32) -> Mask {
    let mut m = Mask::new(w, h).unwrap();
    for y in y0..y0 + side {
        for x in x0..x0 + side {
            m.set(x, y);
        }
    }
    m
}

fn pixel(m: &Mat, x: i32, y: i32) -> [u8; 3] {
    let v = m.at_2d::<core::Vec3b>(y, x).unwrap();
    [v[0], v[1], v[2]]
}

#[test]
fn numbers_and_legend_never_cover_a_detection() {
    // A dozen cracks on a 512×512 photo: diagonal and horizontal lines close together.
    let photo = Mat::new_rows_cols_with_default(512, 512, CV_8UC3, Scalar::all(128.0)).unwrap();
    let mut drawn = Vec::new();
    for k in 0..12u32 {
        let mut mask = Mask::new(512, 512).unwrap();
        for t in 0..200u32 {
            let (x, y) = if k % 2 == 0 {
                (20 + t, 30 + k * 38 + t / 4)
            } else {
                (300 + t / 2, 10 + k * 36 + t / 8)
            };
            for w in 0..3 {
                mask.set(x.min(511), (y + w).min(511));
            }
        }
        drawn.push(Drawn {
            class: "crack".into(),
            mask,
            label: format!("crack 0.9{k} L 200 px"),
        });
    }
    let plain = shapes_on(&photo, &drawn, 1.0).unwrap();
    let out = overlay(&photo, &drawn, None).unwrap();
    assert_eq!(out.cols(), 512);
    assert!(out.rows() > 512, "a legend strip is added below the photo");
    let (mut covered, mut on) = (0, 0);
    for d in &drawn {
        for y in 0..512 {
            for x in 0..512 {
                if d.mask.get(x, y) {
                    on += 1;
                    let (a, b) = (
                        plain.at_2d::<core::Vec3b>(y as i32, x as i32).unwrap(),
                        out.at_2d::<core::Vec3b>(y as i32, x as i32).unwrap(),
                    );
                    covered += usize::from(a != b);
                }
            }
        }
    }
    assert!(on > 5000);
    assert_eq!(
        covered, 0,
        "a number or label covers {covered} of {on} crack pixels"
    );
    // Every number is drawn: the photo differs from the shapes alone away from the cracks.
    let differs = (0..512)
        .flat_map(|y| (0..512).map(move |x| (x, y)))
        .filter(|&(x, y)| {
            plain.at_2d::<core::Vec3b>(y, x).unwrap() != out.at_2d::<core::Vec3b>(y, x).unwrap()
        })
        .count();
    assert!(differs > 12 * 50, "only {differs} pixels of numbers");
}

#[test]
fn overlay_draws_the_detection_where_it_is_and_nowhere_else() {
    let photo = grey(400, 300);
    let d = Drawn {
        class: "crack".into(),
        mask: square(400, 300, 100, 100, 80),
        label: "crack".into(),
    };
    let out = overlay(&photo, &[d], Some(200)).unwrap();
    // The photo's 200×150, then the legend strip.
    assert_eq!(out.cols(), 200);
    assert!(out.rows() > 150);
    // Inside the (halved) square: tinted red. Far away: the photo's grey.
    let inside = pixel(&out, 70, 70);
    assert!(inside[2] > inside[0] + 40, "{inside:?}");
    assert_eq!(pixel(&out, 190, 140), [128, 128, 128]);
    assert_eq!(
        pixel(&out, 190, out.rows() - 2),
        [250, 250, 250],
        "the legend's ground"
    );
    // The outline, at the square's left edge.
    let edge = pixel(&out, 50, 75);
    assert!(edge[2] > 200 && edge[0] < 100, "{edge:?}");
}

fn cells(n: usize) -> Vec<Cell> {
    (0..n)
        .map(|_| {
            let photo = grey(600, 400);
            let mask = square(600, 400, 250, 150, 100);
            let window = crop_window(&mask, 600, 400);
            Cell {
                crop: Mat::roi(&photo, window).unwrap().try_clone().unwrap(),
                window,
                mask,
                class: "crack".into(),
                caption: vec!["2024-05-01".into(), "a.jpg".into()],
                earlier: None,
            }
        })
        .collect()
}

#[test]
fn a_thumbnail_fits_its_square_and_outlines_the_defect() {
    let cell = cells(1).remove(0);
    let t = thumbnail(&cell, 120).unwrap();
    assert_eq!((t.cols(), t.rows()), (120, 120));
    // The square's left edge (photo x 250) is outlined in the crack colour.
    let scale = 120.0 / f64::from(cell.window.width);
    let x = ((250 - cell.window.x) as f64 * scale).round() as i32;
    let edge = (x - 1..=x + 1)
        .map(|x| pixel(&t, x, 60))
        .max_by_key(|p| p[2])
        .unwrap();
    assert!(edge[2] > 180 && edge[0] < 120, "{edge:?}");
    assert_eq!(pixel(&t, 2, 2), [128, 128, 128]);
}

#[test]
fn chain_view_lays_out_cells_and_draws_the_match_lines() {
    let link = Link {
        a: 0,
        b: 1,
        points: vec![[300.0, 200.0, 300.0, 200.0]],
        votes: 1,
    };
    let (out, drawing) = chain_view("chain 1", &cells(2), &[link], 0).unwrap();
    assert_eq!(drawing, Drawing { links: 1, lines: 1 });
    assert_eq!(out.cols(), 2 * CELL + 3 * GAP);
    assert_eq!(out.rows(), HEADER + CELL + CAPTION + 2 * GAP + FOOTER);
    // The line between the two crops' centres crosses the gap between the cells.
    let gap_x = GAP + CELL + GAP / 2;
    let y = HEADER + CELL / 2;
    let px = pixel(&out, gap_x, y);
    assert_ne!(px, [32, 36, 40], "no match line across the gap");
    let png = encode(&out, Encoding::Png).unwrap();
    assert_eq!(&png[..4], b"\x89PNG");
}

#[test]
fn a_chain_of_twelve_draws_a_spanning_tree_between_neighbours_only() {
    // Every occurrence matched with every other, 60 voting matches each.
    let n = 12;
    let mut links = Vec::new();
    for a in 0..n {
        for b in a + 1..n {
            links.push(Link {
                a,
                b,
                points: (0..60)
                    .map(|k| [260.0 + k as f32, 200.0, 260.0 + k as f32, 200.0])
                    .collect(),
                votes: (60 + a + b) as i64,
            });
        }
    }
    let drawn = drawn_links(n, &links);
    // A tree over the 12 cells (3 rows of 4, connected through neighbours): 11 links, each
    // between cells side by side or one above the other.
    assert_eq!(drawn.len(), n - 1);
    for &k in &drawn {
        let (a, b) = (links[k].a, links[k].b);
        assert!(neighbours(a, b), "{a}-{b} are not neighbours");
    }
    let mut joined = Joined::new(n);
    for &k in &drawn {
        assert!(
            joined.join(links[k].a, links[k].b),
            "a cycle in the drawn links"
        );
    }
    let (_, drawing) = chain_view("chain 2", &cells(n), &links, 0).unwrap();
    assert_eq!(drawing.links, n - 1);
    assert!(
        drawing.lines <= (n - 1) * LINES_PER_LINK,
        "{} lines for {} links",
        drawing.lines,
        drawing.links
    );
    assert!(drawing.lines >= n - 1, "{drawing:?}");
    // Links between cells apart are left out even when no neighbour link joins them: two
    // cells in different rows and columns.
    let far = [Link {
        a: 0,
        b: 5,
        points: vec![[300.0, 200.0, 300.0, 200.0]],
        votes: 9,
    }];
    assert!(drawn_links(6, &far).is_empty());
}

#[test]
fn the_earlier_outline_is_drawn_where_the_homography_carries_it() {
    let mut two = cells(2);
    // The earlier occurrence: a square at x 230 in its own photo, carried 20 px left by the
    // homography, to x 210 in the later photo, partly beside the later square (x 250).
    two[0].mask = square(600, 400, 230, 150, 100);
    two[0].window = crop_window(&two[0].mask, 600, 400);
    let shift = [[1.0, 0.0, -20.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let (plain, _) = chain_view("c", &two, &[], 0).unwrap();
    two[1].earlier = Some((0, shift));
    let (out, _) = chain_view("c", &two, &[], 0).unwrap();
    let differs = |x0: i32, y0: i32, w: i32, h: i32| {
        (y0..y0 + h)
            .flat_map(|y| (x0..x0 + w).map(move |x| (x, y)))
            .filter(|&(x, y)| pixel(&plain, x, y) != pixel(&out, x, y))
            .count()
    };
    // Only the second cell changes, and there along the carried square's outline.
    assert_eq!(differs(GAP, HEADER, CELL, CELL), 0);
    assert!(differs(GAP + CELL + GAP, HEADER, CELL, CELL) > 100);
    // Its left edge, at photo x 210, is drawn white on the second crop.
    let win = two[1].window;
    let scale = f64::from(CELL) / f64::from(win.width.max(win.height));
    let x = GAP + CELL + GAP + ((210 - win.x) as f64 * scale).round() as i32;
    let y = HEADER + ((200 - win.y) as f64 * scale).round() as i32;
    let edge = (x - 1..=x + 1).map(|x| pixel(&out, x, y)).max().unwrap();
    assert!(edge.iter().all(|&c| c > 170), "{edge:?} at ({x}, {y})");
}

#[test]
fn pair_view_is_the_requested_height_with_both_photos() {
    let (a, b) = (grey(400, 300), grey(300, 300));
    let out = pair_view(&a, &b, &[[10.0, 10.0, 20.0, 20.0]], "pair", 150).unwrap();
    assert_eq!(out.rows(), 150 + HEADER);
    assert_eq!(out.cols(), 200 + GAP + 150);
    let jpg = encode(&fit_width(out, Some(100)).unwrap(), Encoding::Jpeg).unwrap();
    let back = image::load_from_memory(&jpg).unwrap();
    assert_eq!(back.width(), 100);
}
