use crate::upload::clean_file_name;

#[test]
fn file_names_lose_directories_and_control_characters() {
    assert_eq!(clean_file_name(Some("../../etc/passwd")), "passwd");
    assert_eq!(
        clean_file_name(Some("C:\\photos\\DJI_0001.JPG")),
        "DJI_0001.JPG"
    );
    assert_eq!(clean_file_name(Some("a\0b\u{1}c.jpg")), "abc.jpg");
    assert_eq!(clean_file_name(Some("..")), "unnamed");
    assert_eq!(clean_file_name(None), "unnamed");
    assert!(clean_file_name(Some(&"ü".repeat(400))).len() <= 255);
}
